"""Errors as one line and an exit code: 2 for refused input, 1 for a failure; the
traceback only with ``--debug``."""

from __future__ import annotations

import functools

import click
import typer

from flows.cli.session import invocation, say_error

_PLAIN_MESSAGES = {
    "finite_number": "not a finite number",
    "bool_type": "must be true or false",
}


def one_line(text) -> str:
    return " ".join(str(text).split())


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


def _refused_types() -> tuple[type[BaseException], ...]:
    from pydantic import ValidationError

    from flows.environment import InvalidSetting
    from flows.slurm import SlurmUnavailable
    from optimal_control.ocp import SolverOptionError
    from plants.model import ModelNotAvailable
    from storage.store import StoreConfigMismatch, StoreError
    from tasks.prefect_tasks import PlantFailed

    return (
        ValidationError,
        SlurmUnavailable,  # Slurm here cannot take the run's jobs: nothing was created
        PlantFailed,  # the user's plant code fails on the workers: theirs to fix
        SolverOptionError,
        StoreError,
        StoreConfigMismatch,
        ModelNotAvailable,
        FileNotFoundError,
        FileExistsError,
        NotADirectoryError,
        InvalidSetting,
    )


def _explained_types() -> tuple[type[BaseException], ...]:
    """Failures whose message already says what happened and what to do."""
    from flows.prefect_server import ServerDidNotStart

    return (ServerDidNotStart,)


def error_line(command: str, error: BaseException) -> tuple[str, int]:
    """The one line and the exit code of ``error`` raised by ``command``."""
    from pydantic import ValidationError

    if isinstance(error, ValidationError):
        return validation_line(f"{command} config", error), 2
    if isinstance(error, _refused_types()):
        return one_line(error), 2
    if isinstance(error, _explained_types()):
        return f"{command} failed: {one_line(error)}", 1
    return f"{command} failed: {type(error).__name__}: {one_line(error)} (--debug shows the traceback)", 1


# Usage errors and exits are typer's (which vendors its click) or click's to show.
_PASSED_THROUGH = (
    typer.Exit,
    typer.Abort,
    typer.TyperException,
    click.exceptions.Exit,
    click.ClickException,
    click.Abort,
    KeyboardInterrupt,
)


def user_errors(command):
    """A command whose errors end it with :func:`error_line` on stderr."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except _PASSED_THROUGH:
            raise
        except Exception as error:
            if invocation().debug:
                raise
            line, code = error_line(command.__name__, error)
            say_error(line)
            raise typer.Exit(code) from None

    return wrapper
