"""``mpc-factory generate``: a campaign's pending chunks solved on Dask, under Prefect."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from flows.cli.errors import one_line, user_errors
from flows.cli.layering import SHOW_CONFIG, check_cluster, config_option, layered_config, require, show_if_asked
from flows.cli.options import CLUSTER, DASK_ADDRESS, WORKERS, ClusterKind
from flows.cli.progress import stage_progress
from flows.cli.session import app, invocation, say, say_error
from flows.cli.signals import resumable
from flows.cli.tables import print_generate_summary


def _field(name: str, extra: str = "") -> str:
    from flows.config import GenerateConfig

    description = GenerateConfig.model_fields[name].description or ""
    return f"{description} {extra}".strip()


def _default(name: str) -> str:
    from flows.config import GenerateConfig

    return str(GenerateConfig.model_fields[name].default)


_REQUIRED = "Required unless the --config file sets it."


def with_prefect(command: str):
    """Where the runs of ``command`` report (flows.prefect_server.reporting_to_prefect)."""
    from flows.prefect_server import reporting_to_prefect

    label = f"`mpc-factory {' '.join(sys.argv[1:2]) or command}` (pid {os.getpid()})"
    return reporting_to_prefect(label, say, say_error)


@app.command()
@user_errors
def generate(
    ctx: typer.Context,
    store: Annotated[str | None, typer.Option(help=_field("store", _REQUIRED), show_default=False)] = None,
    n_scenarios: Annotated[int | None, typer.Option(help=_field("n_scenarios", _REQUIRED), show_default=False)] = None,
    seed: Annotated[int | None, typer.Option(help=_field("seed", _REQUIRED), show_default=False)] = None,
    model: Annotated[str | None, typer.Option(help=_field("model"), show_default=_default("model"))] = None,
    nominal_w: Annotated[
        bool | None,
        typer.Option("--nominal-w/--sampled-w", help=_field("nominal_w"), show_default="--sampled-w"),
    ] = None,
    horizon: Annotated[int | None, typer.Option(help=_field("horizon"), show_default="the model's")] = None,
    chunk_size: Annotated[
        int | None, typer.Option(help=_field("chunk_size"), show_default=_default("chunk_size"))
    ] = None,
    workers: Annotated[int | None, WORKERS] = None,
    dask_address: Annotated[str | None, DASK_ADDRESS] = None,
    cluster: Annotated[ClusterKind | None, CLUSTER] = None,
    config: Annotated[
        Path | None,
        config_option(
            "generate config (campaign and execution: model, n_scenarios, seed, horizon, dt, w_sigma, "
            "ipopt_options, store, chunk_size, ...)"
        ),
    ] = None,
    show_config: Annotated[bool, SHOW_CONFIG] = False,
) -> None:
    """Run the generate flow: solve a campaign's pending chunks on Dask, under Prefect; resumes.

    With PREFECT_API_URL set the run reports to that Prefect server; without it, it runs on Prefect's
    temporary local (ephemeral) server, recording to the database of PREFECT_HOME.
    """
    from storage.lease import StoreLease, offered

    cfg = _generate_config(ctx, config, show_config)
    # The lease, before any server or cluster starts: a busy store is refused in one
    # line naming its owner's host, pid and command; the flow uses this same lease.
    lease = StoreLease(cfg.store, cfg.storage_options).acquire()
    try:
        stopped = resumable("generate", lambda: f"run the same command to resume{_pending_note(cfg)}")
        with stopped, offered(lease), with_prefect("generate"):
            say(f"cluster: {cfg.cluster_description}")
            summary = _generate_with_progress(cfg)
    finally:
        lease.release()
    print_generate_summary(summary)


def _generate_config(ctx: typer.Context, config: Path | None, show_config: bool):
    """The command's GenerateConfig, checked against its solver options and its store: a
    file, a foreign directory, a damaged or mismatched store is refused here, in one line,
    before Prefect starts (a failure inside the flow comes with Prefect's traceback)."""
    from flows.config import GenerateConfig
    from optimal_control.ocp import check_solver_options
    from storage.store import TrajectoryStore

    fields = layered_config(ctx, config)
    require(fields, ("store", "n_scenarios", "seed"))
    cfg = GenerateConfig(**fields)
    show_if_asked(cfg, show_config)
    check_cluster(cfg)
    campaign = cfg.campaign
    check_solver_options(campaign.nlp_solver, campaign.ipopt_options, campaign.fatrop_options)
    TrajectoryStore.open_existing(cfg.store, cfg.campaign, cfg.chunk_size, cfg.storage_options)
    return cfg


def _generate_with_progress(cfg) -> dict:
    """The generate flow's summary, a progress bar following its chunks; a run whose chunks
    failed ends the command with one line (refused input goes to :func:`user_errors`)."""
    from pydantic import ValidationError

    from flows.generate import generate as generate_flow
    from flows.generate import listening
    from flows.slurm import SlurmUnavailable
    from storage.store import StoreConfigMismatch, StoreError
    from tasks.prefect_tasks import PlantFailed

    with stage_progress() as on_event:
        try:
            with listening(on_event):
                return generate_flow(cfg)
        except (StoreConfigMismatch, StoreError, ValidationError, SlurmUnavailable, PlantFailed):
            raise  # refused input, or the plant's code: user_errors' one line, exit 2, no resume advice
        except Exception as error:  # failed chunks: the rest is written, a re-run resumes
            if invocation().debug:
                raise
            say_error(
                f"generate failed: {one_line(error)}; the chunks written so far are "
                "kept and the same command resumes (--debug shows the traceback)"
            )
            raise typer.Exit(1) from None


def _pending_note(cfg) -> str:
    """How many scenarios the interrupted store has left, for the resume hint."""
    from storage.store import TrajectoryStore

    try:
        counts = TrajectoryStore(cfg.store, cfg.storage_options).counts()
    except Exception:  # noqa: BLE001 - the store may not exist yet
        return ""
    return f" ({counts['pending']} scenarios pending)"
