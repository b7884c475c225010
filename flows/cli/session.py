"""The ``mpc-factory`` application object, its consoles, and the state of one invocation."""

from __future__ import annotations

import os
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Annotated

import typer
from rich.console import Console

#: Environment variable: any non-empty value shows tracebacks, like ``--debug``.
DEBUG_ENV = "MPC_FACTORY_DEBUG"

app = typer.Typer(
    help="mpc-data-factory: learn output-feedback controllers from many OCP solves.",
    no_args_is_help=True,
    add_completion=False,
)
console = Console()
errors = Console(stderr=True)


@dataclass
class Invocation:
    """What one ``mpc-factory`` command learns as it runs: made afresh by each invocation
    (so two in one process, as in the tests, share nothing)."""

    debug: bool = False
    #: The signal that stopped the command, for its exit code (128 + its number).
    stopped_by: int | None = None


_current: ContextVar[Invocation] = ContextVar("mpc_factory_invocation")


def invocation() -> Invocation:
    """The running command's :class:`Invocation` (outside a command, as the environment says)."""
    try:
        return _current.get()
    except LookupError:
        return Invocation(debug=bool(os.environ.get(DEBUG_ENV)))


@app.callback()
def _options(
    debug: Annotated[
        bool, typer.Option("--debug", help=f"Show the traceback of an error (also: {DEBUG_ENV}=1).")
    ] = False,
) -> None:
    _current.set(Invocation(debug=debug or bool(os.environ.get(DEBUG_ENV))))


def say_error(line: str, style: str = "red") -> None:
    """One line on stderr, as written (no markup, no highlighting, never wrapped)."""
    errors.print(line, style=style, markup=False, highlight=False, soft_wrap=True)


def say(line: str) -> None:
    console.print(line, highlight=False)
