"""The nightly campaign: a fresh scenario cloud every night, resumable within the night.

``generate_nightly(config)`` runs the generate flow with ``{date}`` in the store URL
replaced by the night's date (the scheduled start, in the schedule's timezone) and
the seed offset by that date (``seed + YYYYMMDD``), so each night solves new
scenarios into its own store, and a re-run of the same night resumes it.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from prefect import flow, get_run_logger
from prefect.context import FlowRunContext

from flows.config import GenerateConfig
from flows.generate import generate
from flows.runs import label_this_run


def night_of(run_start: dt.datetime | None) -> dt.date:
    return (run_start or dt.datetime.now(dt.UTC)).date()


def nightly_campaign(config: GenerateConfig, night: dt.date) -> GenerateConfig:
    if "{date}" not in config.store:
        raise ValueError(f"store: a nightly store URL must contain {{date}}, got {config.store!r}")
    return config.model_copy(
        update={
            "store": config.store.replace("{date}", night.isoformat()),
            "seed": config.seed + int(night.strftime("%Y%m%d")),
        }
    )


@flow(
    name="generate-nightly",
    description="Tonight's campaign: a fresh cloud into a dated store; resumable.",
    validate_parameters=True,
)
def generate_nightly(config: GenerateConfig, night: dt.date | None = None) -> dict[str, Any]:
    label_this_run()
    if night is None:
        context = FlowRunContext.get()
        expected = context.flow_run.expected_start_time if context and context.flow_run else None
        night = night_of(expected)
    campaign = nightly_campaign(config, night)
    get_run_logger().info("night %s: store %s, seed %d", night, campaign.store, campaign.seed)
    return generate(campaign)
