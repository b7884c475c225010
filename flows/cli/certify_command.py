"""``mpc-factory certify``: a probabilistic performance certificate of an exported controller."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from flows.cli.errors import user_errors
from flows.cli.generate_command import with_prefect
from flows.cli.layering import SHOW_CONFIG, check_cluster, config_option, layered_config, show_if_asked
from flows.cli.options import CLUSTER, DASK_ADDRESS, WORKERS, ClusterKind
from flows.cli.progress import live_progress
from flows.cli.session import app
from flows.cli.signals import resumable
from flows.cli.tables import print_certify_summary


def _field_help(name: str) -> str:
    from flows.certify_config import CertifyConfig

    return CertifyConfig.model_fields[name].description or ""


@app.command()
@user_errors
def certify(
    ctx: typer.Context,
    controller: Annotated[
        Path,
        typer.Argument(
            metavar="CONTROLLER_DIR",
            help="Exported controller directory (controller.json, model.skops).",
            show_default=False,
        ),
    ],
    epsilon: Annotated[float, typer.Option(help=_field_help("epsilon"))] = 0.05,
    delta: Annotated[float, typer.Option(help=_field_help("delta"))] = 1e-3,
    gap: Annotated[float, typer.Option(help=_field_help("gap"))] = 0.10,
    out: Annotated[Path, typer.Option(help=_field_help("out"))] = Path("runs/certify"),
    failures: Annotated[int, typer.Option(help=_field_help("failures"))] = 0,
    n_scenarios: Annotated[
        int | None, typer.Option(help=_field_help("n_scenarios"), show_default="what epsilon, delta, failures need")
    ] = None,
    seed: Annotated[int | None, typer.Option(help=_field_help("seed"), show_default="4000001")] = None,
    nmpc_scenarios: Annotated[int | None, typer.Option(help=_field_help("nmpc_scenarios"), show_default="all")] = None,
    every: Annotated[int, typer.Option(help=_field_help("every"))] = 10,
    chunk_size: Annotated[int, typer.Option(help=_field_help("chunk_size"))] = 5,
    workers: Annotated[int | None, WORKERS] = None,
    dask_address: Annotated[str | None, DASK_ADDRESS] = None,
    cluster: Annotated[ClusterKind | None, CLUSTER] = None,
    config: Annotated[Path | None, config_option("certify config (controller, out, epsilon, delta, gap, ...)")] = None,
    show_config: Annotated[bool, SHOW_CONFIG] = False,
) -> None:
    """Certify an exported controller: with confidence 1 - delta, P(gap <= gap and bounds held) >= 1 - epsilon.

    Fresh scenarios' J* are solved as resumable campaigns (OUT/stores); the controller, the CE output NMPC
    and the nominal replay run on them; OUT/certificate.json and .md say what each one certifies.
    """
    from flows.certify import certify as certify_flow
    from flows.certify_config import CertifyConfig

    cfg = CertifyConfig(**layered_config(ctx, config))
    show_if_asked(cfg, show_config)
    check_cluster(cfg)
    with resumable("certify", lambda: f"run the same command to resume (stores and records under {cfg.out})"):
        with with_prefect("certify"), live_progress():
            summary = certify_flow(cfg)
    print_certify_summary(summary)
