"""The ``mpc-factory`` command line."""

from __future__ import annotations

import contextlib
import functools
import json
import os
from enum import Enum, StrEnum
from pathlib import Path
from typing import Annotated, NoReturn

import click
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

app = typer.Typer(
    help="mpc-data-factory: learn output-feedback controllers from many OCP solves.",
    no_args_is_help=True,
    add_completion=False,
)
console = Console()
errors = Console(stderr=True)

#: Environment variable: any non-empty value shows tracebacks, like ``--debug``.
DEBUG_ENV = "MPC_FACTORY_DEBUG"
_debug = {"on": False}


@app.callback()
def _options(
    debug: Annotated[
        bool, typer.Option("--debug", help=f"Show the traceback of an error (also: {DEBUG_ENV}=1).")
    ] = False,
) -> None:
    _debug["on"] = debug or bool(os.environ.get(DEBUG_ENV))


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


_PLAIN_MESSAGES = {
    "finite_number": "not a finite number",
    "bool_type": "must be true or false",
}


def validation_line(what: str, error) -> str:
    """A pydantic ValidationError as one line: every field named with its problem."""
    problems = []
    for item in error.errors():
        where = ".".join(str(part) for part in item["loc"]) or "config"
        message = _PLAIN_MESSAGES.get(item["type"], item["msg"].removeprefix("Value error, "))
        if message.startswith((where + ":", where + ".")):  # our own validators name the field
            problems.append(message)
        else:
            problems.append(f"{where}: {message} (got {item.get('input')!r})")
    return f"invalid {what}: " + "; ".join(problems)


def _user_errors(command):
    """Errors of a command as one clear line on stderr (exit 2 for refused input, 1 for a
    failure); the traceback only with --debug."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        from pydantic import ValidationError

        from flows.environment import InvalidSetting
        from flows.prefect_server import ServerDidNotStart
        from flows.slurm import SlurmUnavailable
        from optimal_control.ocp import SolverOptionError
        from plants.model import ModelNotAvailable
        from storage.store import StoreConfigMismatch, StoreError

        refused = (
            ValidationError,
            SolverOptionError,
            StoreError,
            StoreConfigMismatch,
            ModelNotAvailable,
            FileNotFoundError,
            FileExistsError,
            NotADirectoryError,
            InvalidSetting,
        )
        try:
            return command(*args, **kwargs)
        # Usage errors and exits are typer's (which vendors its click) or click's to show.
        except (
            typer.Exit,
            typer.Abort,
            typer.TyperException,
            click.exceptions.Exit,
            click.ClickException,
            click.Abort,
            KeyboardInterrupt,
        ):
            raise
        except Exception as error:
            if _debug["on"]:
                raise
            if isinstance(error, ValidationError):
                line, code = validation_line(f"{command.__name__} config", error), 2
            elif isinstance(error, refused):
                line, code = _one_line(error), 2
            elif isinstance(error, (ServerDidNotStart, SlurmUnavailable)):  # says what happened and what to do
                line, code = f"{command.__name__} failed: {_one_line(error)}", 1
            else:
                line, code = (
                    (
                        f"{command.__name__} failed: {type(error).__name__}: {_one_line(error)} "
                        "(--debug shows the traceback)"
                    ),
                    1,
                )
            errors.print(line, style="red", markup=False, highlight=False, soft_wrap=True)
            raise typer.Exit(code) from None

    return wrapper


@app.command()
def models() -> None:
    """List the registered plant models."""
    from plants.model import available_models, get_model

    table = Table("name", "states", "inputs", "outputs", "parameters", "N", "dt")
    for name in available_models():
        plant = get_model(name)
        table.add_row(
            name,
            ", ".join(plant.state_names),
            ", ".join(plant.input_names),
            ", ".join(plant.output_names),
            ", ".join(plant.param_names),
            str(plant.horizon),
            str(plant.dt),
        )
    console.print(table)


@app.command()
@_user_errors
def info(store: Annotated[str, typer.Argument(help="Store path or fsspec URL.")]) -> None:
    """Show a store's campaign config and its pending / solved / failed counts."""
    from plants.model import is_registered
    from storage.store import TrajectoryStore

    handle = TrajectoryStore(store)
    # The config as stored: reading it needs no model, and imports no code it names.
    console.print_json(handle.attrs["campaign_config"])
    if not is_registered(handle.spec.model):
        console.print(
            f"model {handle.spec.model!r} is not loaded here (a store never imports code); the data reads without it",
            highlight=False,
        )
    console.print(f"chunks: {handle.n_chunks} of {handle.chunk_size} scenarios")
    console.print(handle.counts())


@app.command()
@_user_errors
def check(
    store: Annotated[str, typer.Argument(help="Store path or fsspec URL.")],
    sample: Annotated[int, typer.Option(min=0, help="Solved scenarios re-simulated with scipy's Radau.")] = 8,
    tolerance: Annotated[
        float, typer.Option(min=0.0, help="Largest relative state / cost error of the re-simulation.")
    ] = 1e-3,
    seed: Annotated[int, typer.Option(help="Seed of the re-simulated sample.")] = 0,
) -> None:
    """Integrity report of a store: config and schema, pending or partly written chunks,
    NaN / inf in solved scenarios, input bounds, and solved scenarios re-simulated from
    their stored inputs with an independent integrator. Exit code 1 if anything is wrong."""
    from storage.integrity import check_store

    report = check_store(store, sample=sample, seed=seed, tolerance=tolerance)
    config = json.loads(report.campaign_config)
    console.print(
        f"store {report.url}: schema {report.schema_version}, model {config.get('model')!r}, "
        f"{config.get('n_scenarios')} scenarios in {report.n_chunks} chunks",
        highlight=False,
    )
    if report.counts:
        console.print(", ".join(f"{name} {count}" for name, count in report.counts.items()), highlight=False)
    if report.resimulated:
        worst_state = max(r.state_error for r in report.resimulated)
        worst_cost = max(r.cost_error for r in report.resimulated)
        console.print(
            f"re-simulated {len(report.resimulated)} solved scenarios with Radau: max relative "
            f"state error {worst_state:.2e}, cost error {worst_cost:.2e}",
            highlight=False,
        )
    for finding in report.findings:
        style = "red" if finding.severity == "error" else "yellow"
        console.print(
            f"{finding.severity}: {finding.what}: {finding.detail}",
            style=style,
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
    console.print("OK" if report.ok else "DAMAGED: see the errors above", style="green" if report.ok else "red")
    if not report.ok:
        raise typer.Exit(1)


@app.command("solve-local")
@_user_errors
def solve_local(
    ctx: typer.Context,
    store: Annotated[
        str | None,
        typer.Option(help="Store path or fsspec URL (created if missing); required unless --config sets it."),
    ] = None,
    n_scenarios: Annotated[int, typer.Option(help="Number of scenarios.")] = 48,
    seed: Annotated[int, typer.Option(help="Campaign seed.")] = 0,
    model: Annotated[str, typer.Option(help="Registered model name.")] = "parallel_reactor",
    nominal_w: Annotated[bool, typer.Option(help="Fix w at its nominal value.")] = False,
    horizon: Annotated[int | None, typer.Option(help="Horizon N (model default if unset).")] = None,
    chunk_size: Annotated[int, typer.Option(help="Scenarios per chunk.")] = 8,
    config: Annotated[
        Path | None, _config_option("generate config (the campaign, store and chunk_size; no cluster is used)")
    ] = None,
    show_config: Annotated[bool, _SHOW_CONFIG] = False,
) -> None:
    """Solve a campaign in this process, chunk by chunk (no Prefect, no Dask); resumes."""
    from flows.config import GenerateConfig
    from storage.lease import StoreLease
    from storage.store import TrajectoryStore
    from tasks.solving import solve_chunk

    fields = _layered_config(ctx, config)
    _missing(fields, ("store",))
    cfg = GenerateConfig(**fields)
    if show_config:
        _show(cfg)
    store, spec, chunk_size = cfg.store, cfg.campaign, cfg.chunk_size
    from optimal_control.ocp import check_solver_options

    check_solver_options(spec.nlp_solver, spec.ipopt_options, spec.fatrop_options)
    with StoreLease(store) as lease:  # one writer per store: a second run refuses, naming this one
        handle = TrajectoryStore.open_or_create(store, spec, chunk_size)
        pending = handle.pending_chunks()
        columns = (TextColumn("solving"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        with Progress(*columns, console=console) as progress:
            bar = progress.add_task("chunks", total=len(pending))
            for chunk in pending:
                solve_chunk(handle.url, chunk, fence=lease.fence())  # stops if the lease was taken over
                progress.advance(bar)
    console.print(handle.counts())


def _reconcile() -> None:
    import sys

    from flows.runs import reconcile_and_report

    reconcile_and_report(f"`mpc-factory {' '.join(sys.argv[1:2])}` (pid {os.getpid()})", console.print, errors.print)


@contextlib.contextmanager
def _prefect_api():
    """Report to PREFECT_API_URL, or to a temporary local server for this command
    (flows.prefect_server: in its own session, stopped with this process)."""
    from prefect.settings import PREFECT_API_URL, PREFECT_HOME, temporary_settings

    from flows.prefect_server import TemporaryServer

    api_url = PREFECT_API_URL.value()
    if api_url:
        console.print(f"Prefect: reporting to {api_url}", highlight=False)
        _reconcile()
        yield
        return
    console.print(
        "Prefect: no PREFECT_API_URL, running on a temporary local server "
        f"(runs recorded under {PREFECT_HOME.value()})",
        highlight=False,
    )
    server = TemporaryServer(dies_with_parent=True)
    console.print(
        f"Starting temporary server on http://127.0.0.1:{server.port} (waiting up to {server.timeout:g} s)",
        highlight=False,
    )
    server.start()
    console.print(f"temporary server answered in {server.startup_seconds:.1f} s", highlight=False)
    try:
        with temporary_settings(updates={PREFECT_API_URL: server.api_url}):
            _reconcile()
            yield
    finally:
        if server.running():
            # The run's last logs and events go to the server before it stops: Prefect's
            # senders would otherwise retry a dead server for a minute at exit.
            try:
                from prefect.events.worker import EventsWorker
                from prefect.logging.handlers import APILogWorker

                APILogWorker.drain_all(timeout=10)
                EventsWorker.drain_all(timeout=10)
            except Exception:  # noqa: BLE001 - logs are best effort, the stop is not
                pass
        server.stop()


#: The signal that stopped this command, for its exit code (128 + the signal's number).
_stopped_by: dict = {"signal": None}


def _silence_dead_pipes() -> None:
    """Point stdout and stderr at /dev/null as soon as they are pipes whose reader is gone
    (a Ctrl-C reaches ``| tee`` too; a reader killed on its own): every later write would
    fail, and a failing write (a log line, the progress bar, the last message) must not
    turn a stop into a crash.  Blocks until no pipe is left to watch: run it in a thread."""
    import select
    import stat

    poller = select.poll()
    watching = set()
    for fd in (1, 2):
        try:
            if stat.S_ISFIFO(os.fstat(fd).st_mode):
                poller.register(fd, 0)  # no events asked: poll wakes on POLLERR / POLLHUP only
                watching.add(fd)
        except OSError:
            pass
    while watching:
        for fd, _ in poller.poll():
            if fd in watching:
                poller.unregister(fd)
                watching.discard(fd)
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, fd)
                os.close(devnull)


@contextlib.contextmanager
def _stop_on_signals():
    """Ctrl-C and SIGTERM stop the run within seconds, whatever stdout and stderr are: the
    run unwinds (the flow run is marked Crashed, the cluster and the lease are closed)
    instead of vanishing with its run left Running.  A pipe whose reader died (with the
    same Ctrl-C, or killed) is silenced the moment it breaks; a second signal during the
    unwinding gives the leases back and exits at once."""
    import signal
    import threading

    threading.Thread(target=_silence_dead_pipes, name="dead-pipe watch", daemon=True).start()

    def interrupt(signum, frame):
        if _stopped_by["signal"] is not None:  # the second Ctrl-C: stop now, lease released
            from storage.lease import release_all

            release_all()
            os._exit(128 + signum)
        _stopped_by["signal"] = signum
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    previous = {number: signal.signal(number, interrupt) for number in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def _interrupted(what: str, resume: str) -> NoReturn:
    errors.print(
        f"{what} interrupted: what was written is kept (in-flight chunks stay pending), "
        f"the Prefect run is marked Crashed; {resume}",
        style="yellow",
        markup=False,
        highlight=False,
        soft_wrap=True,
    )
    # 130 for Ctrl-C, 143 for SIGTERM: what a shell reports for a process they stopped.
    raise typer.Exit(128 + (_stopped_by["signal"] or 2))


def _field_help(name: str, extra: str = "") -> str:
    from flows.config import GenerateConfig

    description = GenerateConfig.model_fields[name].description or ""
    return f"{description} {extra}".strip()


def _field_default(name: str):
    from flows.config import GenerateConfig

    return GenerateConfig.model_fields[name].default


def _read_config_file(path: Path) -> dict:
    import yaml

    try:
        fields = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise typer.BadParameter(f"{path}: not JSON/YAML ({error})", param_hint="--config") from None
    if not isinstance(fields, dict):
        raise typer.BadParameter(f"{path}: must hold a mapping of config fields", param_hint="--config")
    return fields


def _config_option(what: str):
    return typer.Option(
        help=f"JSON or YAML file of {what} fields; a flag given on the command line overrides "
        "the file, a flag left out does not.",
        exists=True,
        dir_okay=False,
        show_default="none",
    )


_SHOW_CONFIG = typer.Option("--show-config", help="Print the config this command would run with, as JSON, and exit.")

#: Parameters of a command that are not config fields.
_NOT_FIELDS = ("config", "show_config")


def _layered_config(ctx: typer.Context, config: Path | None, rename=None, expand=None) -> dict:
    """A command's config fields, the same way for every command: the defaults of its
    flags, then the ``--config`` file, then only the flags actually given (on the command
    line or through their environment variable).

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
    layers = [{k: v for k, v in defaults.items() if v is not None}, _read_config_file(config) if config else {}, given]
    fields: dict = {}
    for layer in layers:
        layer = expand(layer) if expand else layer
        section, kind = fields.get("cluster"), layer.get("cluster")
        if isinstance(section, dict) and kind == "slurm":  # --cluster slurm keeps the file's section
            layer = {**layer, "cluster": {**section, "kind": kind}}
        fields.update(layer)
    return fields


class ClusterKind(StrEnum):
    local = "local"
    slurm = "slurm"


_CLUSTER = typer.Option(
    help="slurm: Dask workers as Slurm jobs (sized by the config's cluster section: jobs, cores, memory, "
    "walltime, partition, account; docs/operations.md); local: a temporary LocalCluster.",
    show_default="the config's, else local",
)


def _check_cluster(cfg) -> None:
    if cfg.cluster is not None:
        from flows.slurm import require_slurm

        require_slurm()


def _missing(fields: dict, required: tuple[str, ...]) -> None:
    missing = [name for name in required if name not in fields]
    if missing:
        flags = ", ".join("--" + name.replace("_", "-") for name in missing)
        raise typer.BadParameter(f"missing {flags} (give the flags or set them in --config)")


def _show(cfg) -> None:
    """--show-config: the validated config as JSON, then exit."""
    console.print_json(cfg.model_dump_json())
    raise typer.Exit(0)


@app.command()
@_user_errors
def generate(
    ctx: typer.Context,
    store: Annotated[
        str | None,
        typer.Option(help=_field_help("store", "Required unless the --config file sets it."), show_default=False),
    ] = None,
    n_scenarios: Annotated[
        int | None,
        typer.Option(help=_field_help("n_scenarios", "Required unless the --config file sets it."), show_default=False),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option(help=_field_help("seed", "Required unless the --config file sets it."), show_default=False),
    ] = None,
    model: Annotated[
        str | None, typer.Option(help=_field_help("model"), show_default=str(_field_default("model")))
    ] = None,
    nominal_w: Annotated[
        bool | None,
        typer.Option("--nominal-w/--sampled-w", help=_field_help("nominal_w"), show_default="--sampled-w"),
    ] = None,
    horizon: Annotated[int | None, typer.Option(help=_field_help("horizon"), show_default="the model's")] = None,
    chunk_size: Annotated[
        int | None, typer.Option(help=_field_help("chunk_size"), show_default=str(_field_default("chunk_size")))
    ] = None,
    workers: Annotated[int | None, typer.Option(help=_field_help("workers"), show_default="one per CPU core")] = None,
    dask_address: Annotated[
        str | None,
        typer.Option(
            help=_field_help("dask_address"),
            envvar="MPC_FACTORY_DASK_ADDRESS",
            show_default="none: a temporary LocalCluster",
        ),
    ] = None,
    cluster: Annotated[ClusterKind | None, _CLUSTER] = None,
    config: Annotated[
        Path | None,
        _config_option(
            "generate config (campaign and execution: model, n_scenarios, seed, horizon, dt, w_sigma, "
            "ipopt_options, store, chunk_size, ...)"
        ),
    ] = None,
    show_config: Annotated[bool, _SHOW_CONFIG] = False,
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
        with _stop_on_signals(), offered(lease), _prefect_api():
            console.print(f"cluster: {cfg.cluster_description}", highlight=False)
            summary = _generate_with_progress(cfg)
    except KeyboardInterrupt:
        if _debug["on"]:
            raise
        _interrupted("generate", f"run the same command to resume{_pending_note(cfg)}")
    finally:
        lease.release()
    _print_generate_summary(summary)


def _generate_config(ctx: typer.Context, config: Path | None, show_config: bool):
    """The command's GenerateConfig, checked against its solver options and its store: a
    file, a foreign directory, a damaged or mismatched store is refused here, in one line,
    before Prefect starts (a failure inside the flow comes with Prefect's traceback)."""
    from flows.config import GenerateConfig
    from optimal_control.ocp import check_solver_options
    from storage.store import TrajectoryStore

    fields = _layered_config(ctx, config)
    _missing(fields, ("store", "n_scenarios", "seed"))
    cfg = GenerateConfig(**fields)
    if show_config:
        _show(cfg)
    _check_cluster(cfg)
    campaign = cfg.campaign
    check_solver_options(campaign.nlp_solver, campaign.ipopt_options, campaign.fatrop_options)
    TrajectoryStore.open_existing(cfg.store, cfg.campaign, cfg.chunk_size, cfg.storage_options)
    return cfg


def _generate_with_progress(cfg) -> dict:
    """The generate flow's summary, a progress bar following its chunks; a run whose chunks
    failed ends the command with one line (refused input goes to :func:`_user_errors`)."""
    from pydantic import ValidationError

    from flows.generate import generate as generate_flow
    from flows.generate import listening
    from storage.store import StoreConfigMismatch, StoreError

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=False) as progress:
        bar = progress.add_task("planning", total=None)

        def on_event(event: str, payload: dict) -> None:
            if event == "planned":
                progress.update(
                    bar, total=len(payload["pending"]), completed=0, description=f"chunks of {payload['store']}"
                )
            elif event == "chunk":
                progress.advance(bar)

        try:
            with listening(on_event):
                return generate_flow(cfg)
        except (StoreConfigMismatch, StoreError, ValidationError):
            raise
        except Exception as error:  # failed chunks: the rest is written, a re-run resumes
            if _debug["on"]:
                raise
            errors.print(
                f"generate failed: {_one_line(error)}; the chunks written so far are "
                "kept and the same command resumes (--debug shows the traceback)",
                style="red",
                markup=False,
                highlight=False,
                soft_wrap=True,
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


def _print_generate_summary(summary: dict) -> None:
    table = Table("status", "scenarios", title=f"{summary['store']}")
    for name, count in summary["counts"].items():
        table.add_row(name, str(count))
    console.print(table)
    times = summary["solve_time"]
    if times:
        console.print(
            f"solve time: median {times['q50']:.3g} s, p90 {times['q90']:.3g} s, "
            f"max {times['q100']:.3g} s, sum {times['sum']:.3g} s over {times['n']}"
        )
    console.print(
        f"{len(summary['chunks_solved'])} chunks solved in this run "
        f"({summary['scenarios_solved']} scenarios), wall {summary['wall_time']:.1f} s"
    )
    console.print(f"open it with: xarray.open_zarr({summary['store']!r})")


class Scale(StrEnum):
    quick = "quick"
    paper = "paper"


@app.command()
@_user_errors
def reproduce(
    ctx: typer.Context,
    scale: Annotated[
        Scale,
        typer.Option(
            help="quick: minutes on 2 cores (the reactor: n_q 200, n_v 60); paper: n_q 500, n_v 100, 3 forest seeds; "
            "each plant declares its own sizes."
        ),
    ] = Scale.quick,
    out: Annotated[Path, typer.Option(help="Output directory: stores, results, report.md, controllers.")] = Path(
        "runs/reproduce"
    ),
    model: Annotated[
        str,
        typer.Option(
            help="Plant: a registered name (mpc-factory models) or your own module:attr (imported because you name it)."
        ),
    ] = "parallel_reactor",
    workers: Annotated[
        int | None, typer.Option(min=1, help="LocalCluster workers.", show_default="one per CPU core")
    ] = None,
    dask_address: Annotated[
        str | None,
        typer.Option(
            envvar="MPC_FACTORY_DASK_ADDRESS",
            help="Existing Dask scheduler.",
            show_default="none: a temporary LocalCluster",
        ),
    ] = None,
    n_q: Annotated[
        int | None, typer.Option(min=2, help="Training scenarios.", show_default="the plant's at this scale")
    ] = None,
    n_v: Annotated[
        int | None, typer.Option(min=2, help="Validation scenarios.", show_default="the plant's at this scale")
    ] = None,
    baselines: Annotated[
        bool,
        typer.Option(
            "--baselines/--no-baselines",
            help="Also run every controller (replays, nominal and CE output NMPC, learned with and without the "
            "clock, the paper's nominal learner) on the validation cloud: one more table and figure in the "
            "report. The NMPCs solve on line (paper scale: tens of minutes per worker).",
        ),
    ] = False,
    baselines_every: Annotated[int, typer.Option(min=1, help="K: steps between the baselines' NMPC re-solves.")] = 10,
    cluster: Annotated[ClusterKind | None, _CLUSTER] = None,
    config: Annotated[
        Path | None, _config_option("reproduce config (scale, out, model, horizon, M, m_values, n_q, n_v, ...)")
    ] = None,
    show_config: Annotated[bool, _SHOW_CONFIG] = False,
) -> None:
    """The main job: the paper's pipeline end to end (campaigns, sweep over m, report).

    Without PREFECT_API_URL it runs on Prefect's temporary local server.
    """
    from flows.reproduce import ReproduceConfig
    from flows.reproduce import reproduce as reproduce_flow

    config = ReproduceConfig(**_layered_config(ctx, config))
    if show_config:
        _show(config)
    _check_cluster(config)
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out: {out} is a file; give a directory (created if missing)")
    try:
        with _stop_on_signals(), _prefect_api():
            summary = reproduce_flow(config)
    except KeyboardInterrupt:
        if _debug["on"]:
            raise
        _interrupted("reproduce", f"run the same command to resume (stores under {out}/stores)")
    _print_reproduce_summary(summary, config)


def _print_reproduce_summary(summary: dict, config) -> None:
    table = Table(
        "m",
        "samples",
        "ideal gain",
        "learned gain",
        "recovered (paper reading) [95 % CI]",
        "ratio of means [95 % CI]",
        "test acc. (by scenario)",
        title=f"Closed loop on the validation cloud, {config.model}, M = {config.with_plant_sizes().M}",
    )
    for row in summary["rows"]:
        table.add_row(
            str(row["m"]),
            str(row["samples"]),
            f"{row['gain_ideal']:.1%}",
            f"{row['gain_learned']:.1%}",
            f"{row['recovered_advantage']:.1%} [{row['ci'][0]:.1%}, {row['ci'][1]:.1%}]",
            f"{row['ratio_of_means']:.1%} [{row['ratio_ci'][0]:.1%}, {row['ratio_ci'][1]:.1%}]",
            "–" if row["test_accuracy"] != row["test_accuracy"] else f"{row['test_accuracy']:.1%}",
        )
    console.print(table)
    console.print(f"report: {summary['report']}")


def _reproduce_stores(fields: dict) -> dict:
    """--stores DIR stands for the three stores reproduce writes there."""
    fields = dict(fields)
    root = fields.pop("stores", None)
    if root is not None:
        for name in ("train", "ideal", "nominal"):
            fields[f"{name}_store"] = str(Path(root) / f"{name}.zarr")
    return fields


@app.command()
@_user_errors
def aggregate(
    ctx: typer.Context,
    stores: Annotated[
        Path,
        typer.Option(help="Directory holding train.zarr, ideal.zarr and nominal.zarr (the stores reproduce writes)."),
    ] = Path("runs/reproduce/stores"),
    out: Annotated[Path, typer.Option(help="Output directory: relabel stores, aggregate.zarr, aggregate.md.")] = Path(
        "runs/aggregate"
    ),
    rounds: Annotated[int, typer.Option(min=0, max=50, help="Relabel rounds after round 0.")] = 3,
    seeds: Annotated[list[int], typer.Option("--seed", min=0, help="Learner seed (repeat for several).")] = [0],  # noqa: B006 - only read
    cloud_size: Annotated[int, typer.Option(min=1, help="Scenarios the controller runs on per round.")] = 50,
    switch_stride: Annotated[int, typer.Option(min=1, help="Steps between relabel switch times.")] = 25,
    relabel_samples: Annotated[
        int | None,
        typer.Option(min=1, help="Samples per relabel from its switch on.", show_default="m, the paper's harvest"),
    ] = None,
    relabel_starts: Annotated[
        str,
        typer.Option(
            help="continuation (the controller's own inputs) or continuation_and_guesses (then the campaign's "
            "initial guesses; about twice the solve time)."
        ),
    ] = "continuation_and_guesses",
    window: Annotated[
        int | None, typer.Option("--M", min=0, help="Observation window M.", show_default="the plant's (reactor 10)")
    ] = None,
    samples: Annotated[
        int | None,
        typer.Option(
            "--m",
            min=1,
            help="Samples per trajectory and per relabel, m.",
            show_default="the plant's largest swept m (reactor 200)",
        ),
    ] = None,
    n_q: Annotated[
        int | None, typer.Option(min=1, help="Round 0's training scenarios.", show_default="all solved")
    ] = None,
    learner: Annotated[
        str | None,
        typer.Option(help="Learner fitted every round.", show_default="the plant's (reactor rf_classifier)"),
    ] = None,
    workers: Annotated[
        int | None, typer.Option(min=1, help="LocalCluster workers.", show_default="one per CPU core")
    ] = None,
    dask_address: Annotated[
        str | None,
        typer.Option(
            envvar="MPC_FACTORY_DASK_ADDRESS",
            help="Existing Dask scheduler.",
            show_default="none: a temporary LocalCluster",
        ),
    ] = None,
    cluster: Annotated[ClusterKind | None, _CLUSTER] = None,
    config: Annotated[
        Path | None,
        _config_option("aggregate config (train_store, ideal_store, nominal_store, out, rounds, seeds, M, m, ...)"),
    ] = None,
    show_config: Annotated[bool, _SHOW_CONFIG] = False,
) -> None:
    """On-policy data (DAgger): relabel the states the learned feedback visits, refit, evaluate.

    Resumes: the same command finds each round's relabel store and solves only what is pending.
    """
    from flows.aggregate import aggregate as aggregate_flow

    config, stored_model = _aggregate_config(ctx, config, show_config)
    try:
        with _stop_on_signals(), _prefect_api():
            summary = aggregate_flow(config)
    except KeyboardInterrupt:
        if _debug["on"]:
            raise
        _interrupted("aggregate", f"run the same command to resume (relabel stores under {Path(config.out)}/stores)")
    _print_aggregate_summary(summary, config, stored_model)


def _aggregate_config(ctx: typer.Context, config: Path | None, show_config: bool):
    """The command's AggregateConfig with the plant's defaults filled in, and the plant of its
    training store; a missing or damaged store says so before any run."""
    from flows.aggregate import AggregateConfig, with_plant_defaults
    from storage.store import TrajectoryStore

    cfg = AggregateConfig(
        **_layered_config(ctx, config, rename={"window": "M", "samples": "m"}, expand=_reproduce_stores)
    )
    if show_config:
        _show(cfg)
    _check_cluster(cfg)
    for name in ("train_store", "ideal_store", "nominal_store"):
        TrajectoryStore(getattr(cfg, name))
    stored_model = TrajectoryStore(cfg.train_store).spec.model
    return with_plant_defaults(cfg, stored_model), stored_model


def _print_aggregate_summary(summary: dict, config, stored_model: str) -> None:
    table = Table(
        "round",
        "relabel solves",
        "mean J",
        "gap to J* [95 % CI]",
        "vs round 0",
        "advantage over the nominal replay [95 % CI]",
        title=f"Learned output feedback on the validation cloud, {stored_model}, M = {config.M}, m = {config.m}",
    )
    for row in summary["rounds"]:
        table.add_row(
            str(row["round"]),
            str(row["relabel_solves"]),
            f"{row['mean_cost']:.4f}",
            f"{row['gap']:.1%} [{row['gap_ci'][0]:.1%}, {row['gap_ci'][1]:.1%}]",
            f"{row['gap_vs_round0']:.2f}",
            f"{row['advantage_over_replay']:.1%} [{row['advantage_ci'][0]:.1%}, {row['advantage_ci'][1]:.1%}]",
        )
    console.print(table)
    console.print(f"report: {summary['report']}")


def _register_service_commands() -> None:
    import sys

    from dashboards.cli import dashboard

    # flows.deployments imports every flow (prefect, dask, skops: most of the dashboard's
    # start-up time); `mpc-factory dashboard` needs none of them.
    if sys.argv[1:2] != ["dashboard"]:
        from flows.deployments import serve_command

        app.command("serve")(serve_command)
    app.command("dashboard")(dashboard)


_register_service_commands()


if __name__ == "__main__":
    app()
