"""One config, the same way for every command: the defaults of its flags, then the
``--config`` file, then only the flags actually given."""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import typer

from flows.cli.session import console

#: Parameters of a command that are not config fields.
_NOT_FIELDS = ("config", "show_config")

SHOW_CONFIG = typer.Option("--show-config", help="Print the config this command would run with, as JSON, and exit.")


def config_option(what: str):
    return typer.Option(
        help=f"JSON or YAML file of {what} fields; a flag given on the command line overrides "
        "the file, a flag left out does not.",
        exists=True,
        dir_okay=False,
        show_default="none",
    )


def read_config_file(path: Path) -> dict:
    import yaml

    try:
        fields = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise typer.BadParameter(f"{path}: not JSON/YAML ({error})", param_hint="--config") from None
    if not isinstance(fields, dict):
        raise typer.BadParameter(f"{path}: must hold a mapping of config fields", param_hint="--config")
    return fields


def layered_config(ctx: typer.Context, config: Path | None, rename=None, expand=None) -> dict:
    """A command's config fields: the defaults of its flags, then the ``--config`` file,
    then only the flags actually given (on the command line or through their environment
    variable).

    ``rename`` maps a parameter to its config field; ``expand`` turns one layer's fields
    into config fields (a flag that stands for several)."""
    defaults, given = {}, {}
    for name, value in ctx.params.items():
        if name in _NOT_FIELDS:
            continue
        source = ctx.get_parameter_source(name)
        layer = defaults if source is None or source.name in ("DEFAULT", "DEFAULT_MAP") else given
        if isinstance(value, Enum):
            value = value.value
        elif isinstance(value, Path):
            value = str(value)
        layer[(rename or {}).get(name, name)] = value
    layers = [{k: v for k, v in defaults.items() if v is not None}, read_config_file(config) if config else {}, given]
    fields: dict = {}
    for layer in layers:
        layer = expand(layer) if expand else layer
        section, kind = fields.get("cluster"), layer.get("cluster")
        if isinstance(section, dict) and kind == "slurm":  # --cluster slurm keeps the file's section
            layer = {**layer, "cluster": {**section, "kind": kind}}
        fields.update(layer)
    return fields


def require(fields: dict, required: tuple[str, ...]) -> None:
    missing = [name for name in required if name not in fields]
    if missing:
        flags = ", ".join("--" + name.replace("_", "-") for name in missing)
        raise typer.BadParameter(f"missing {flags} (give the flags or set them in --config)")


def show_if_asked(cfg, show_config: bool) -> None:
    """--show-config: the validated config as JSON, then exit."""
    if show_config:
        console.print_json(cfg.model_dump_json())
        raise typer.Exit(0)


def check_cluster(cfg) -> None:
    """A Slurm cluster that cannot take jobs (its commands, slurmctld, the partition) is
    refused before anything starts."""
    if cfg.cluster is not None:
        from flows.slurm import require_slurm

        require_slurm(cfg.cluster)
