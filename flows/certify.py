"""The certify flow: a probabilistic performance certificate of an exported controller.

Given a risk ε, a confidence 1 − δ and a gap γ, it takes the number of fresh scenarios
the bound needs (:func:`closed_loop.certification.samples_needed`, with k allowed
failures; or the N given, to answer the inverse question), draws them from the plant's
sampling law with a seed no training, validation, selection or held-out cloud used,
solves their J* (and their nominal optimum, for the replay) as two campaigns through the
generate flow (stores like any other: resumable, on Dask or Slurm), runs the exported
controller, the CE output NMPC and the nominal replay in closed loop on them, one task
per chunk (:mod:`tasks.certify`, records reused on a rerun), and writes
``<out>/certificate.json`` and ``<out>/certificate.md``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger

from closed_loop.baselines import NmpcSettings
from closed_loop.certification import allowed_failures, samples_needed, statement
from flows.certify_config import USED_SEEDS, CertifyConfig, training_spec
from flows.config import GenerateConfig
from flows.generate import counted_as_finished, generate, task_runner_for, workers_report_here
from flows.reproduce import shared_cluster
from flows.runs import label_this_run
from plants.model import get_model
from storage import schema
from storage.baselines import chunk_key, load_chunk
from storage.store import TrajectoryStore
from tasks.baselines import usable_scenarios
from tasks.certify import (
    CERTIFICATE_MD,
    certificate_markdown,
    controller_certificates,
    controller_digest,
    controller_name,
)
from tasks.prefect_tasks import certify_chunk_task


def _campaigns(config: CertifyConfig, n: int, address: str) -> dict[str, GenerateConfig]:
    """The fresh cloud solved with the true w (J*) and with w0 (the replay): the training
    campaign's law and solver, the certificate's seed and count."""
    description = json.loads((Path(config.controller) / "controller.json").read_text())
    training = training_spec(config.controller)
    base = training.model_dump() if training is not None else {"model": description["model"]}
    base.pop("relabel", None)
    base.pop("nominal_w", None)
    if config.horizon is not None:
        base["horizon"] = config.horizon
    base |= {"n_scenarios": n, "seed": config.seed}
    return {
        name: GenerateConfig(
            **base,
            nominal_w=nominal,
            store=str(Path(config.out) / "stores" / f"{name}.zarr"),
            chunk_size=config.chunk_size,
            dask_address=address,
        )
        for name, nominal in (("ideal", False), ("nominal", True))
    }


def _chunks(config: CertifyConfig, scenarios: list[int]) -> list[tuple[list[int], bool]]:
    """Chunks of scenarios, each with whether the CE NMPC runs on it (the first nmpc_scenarios)."""
    with_nmpc = len(scenarios) if config.nmpc_scenarios is None else config.nmpc_scenarios
    size = config.chunk_size
    return [
        (part[i : i + size], nmpc)
        for part, nmpc in ((scenarios[:with_nmpc], True), (scenarios[with_nmpc:], False))
        for i in range(0, len(part), size)
    ]


def _closed_loops(config: CertifyConfig, stores: dict, digest: str, address: str) -> tuple[list[dict], int]:
    """Every chunk's record (recorded ones reused) and how many were computed now."""
    scenarios = usable_scenarios(stores["ideal"], stores["nominal"])
    nmpc = {"every": config.every, "sigma_y": config.sigma_y}
    NmpcSettings(**nmpc)
    context = {
        "controller": digest,
        "stores": {name: TrajectoryStore(url).attrs["campaign_config"] for name, url in stores.items()},
    }
    chunks = [
        (chunk_key({**context, "nmpc": nmpc if on else None}, part), part, on)
        for part, on in _chunks(config, scenarios)
    ]
    todo = [(key, part, on) for key, part, on in chunks if load_chunk(config.out, key) is None]
    runner = task_runner_for(config.model_copy(update={"dask_address": address, "workers": None, "cluster": None}))
    with runner, workers_report_here():
        futures = [
            runner.submit(
                certify_chunk_task,
                parameters={
                    "scenarios": part,
                    "job": {
                        "ideal_url": stores["ideal"],
                        "nominal_url": stores["nominal"],
                        "controller_dir": str(Path(config.controller).resolve()),
                        "digest": digest,
                        "nmpc": nmpc if on else None,
                        "directory": config.out,
                        "key": key,
                    },
                },
            )
            for key, part, on in todo
        ]
        for _ in counted_as_finished(futures, "closed loops of every controller"):
            pass
    return [load_chunk(config.out, key) for key, _, _ in chunks], len(todo)


def _document(config: CertifyConfig, n: int, stores: dict, records: list[dict], digest: str) -> dict:
    """certificate.json's content."""
    plant = get_model(TrajectoryStore(stores["ideal"]).spec.model)
    spec = TrajectoryStore(stores["ideal"]).spec
    certificates = controller_certificates(records, epsilon=config.epsilon, delta=config.delta, gap=config.gap)
    mine = next(c for c in certificates if c["controller"] == controller_name(config.controller))
    ran = {s for record in records for s in record["scenario"]}
    return {
        "controller": {
            "directory": str(Path(config.controller).resolve()),
            "sha256": digest,
            "name": controller_name(config.controller),
        },
        "plant": plant.name,
        "sampling_law": {
            "seed": config.seed,
            "scenario_ids": [0, n],
            "x0": "uniform in the box [x0_lower, x0_upper]",
            "x0_lower": list(plant.x0_lower),
            "x0_upper": list(plant.x0_upper),
            "w": "w_j = (1 + nu_j) w0_j, nu_j ~ N(0, w_sigma_j), redrawn until every w_j > 0",
            "w_nominal": list(plant.w_nominal),
            "w_sigma": list(spec.w_sigma or plant.w_sigma),
            "horizon": spec.grid.horizon,
            "seeds_avoided": {str(seed): name for seed, name in USED_SEEDS.items()},
        },
        "stores": stores,
        "scenarios_without_J_star": sorted(set(range(n)) - ran),
        "epsilon": config.epsilon,
        "delta": config.delta,
        "gap": config.gap,
        "failures_allowed_by_design": config.failures,
        "scenarios_needed": samples_needed(config.epsilon, config.delta, config.failures),
        "n_scenarios": mine["n_scenarios"],
        "failures": mine["failures"],
        "allowed_failures": allowed_failures(mine["n_scenarios"], config.epsilon, config.delta),
        "certified": mine["certified"],
        "smallest_certified_gap": mine["smallest_certified_gap"],
        "statement": statement(config.epsilon, config.delta, config.gap),
        "controllers": certificates,
    }


@flow(
    name="certify",
    description="A probabilistic performance certificate of an exported controller, beside the CE NMPC and replay.",
    validate_parameters=True,
)
def certify(config: CertifyConfig) -> dict[str, Any]:
    label_this_run()
    started = time.perf_counter()
    logger = get_run_logger()
    n = config.n_scenarios or samples_needed(config.epsilon, config.delta, config.failures)
    digest = controller_digest(config.controller)
    logger.info("certifying %s (sha256 %s) on %d scenarios of seed %d", config.controller, digest, n, config.seed)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    with shared_cluster(config) as address:
        campaigns = _campaigns(config, n, address)
        for campaign in campaigns.values():
            generate(campaign)
        timings["solves"] = time.perf_counter() - started
        stores = {name: campaign.store for name, campaign in campaigns.items()}
        records, computed = _closed_loops(config, stores, digest, address)
        timings["closed loops"] = time.perf_counter() - started - timings["solves"]
    document = _document(config, n, stores, records, digest)
    document["seconds"] = timings | {"total": time.perf_counter() - started}
    (out / schema.CERTIFICATE).write_text(json.dumps(document, indent=2))
    (out / CERTIFICATE_MD).write_text(certificate_markdown(document))
    return {"certificate": str(out / schema.CERTIFICATE), "computed": computed, "chunks": len(records), **document}
