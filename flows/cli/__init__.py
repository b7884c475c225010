"""The ``mpc-factory`` command line, one module per concern: the application and the
state of one invocation (``session``), errors and exit codes (``errors``), signals
(``signals``), config layering (``layering``), the options commands share
(``options``), the closing tables (``tables``), and the commands (``store_commands``,
``generate_command``, ``pipeline_commands``, ``service_commands``; ``dashboard`` comes
from dashboards.cli).  Importing it pulls in neither Prefect nor Dask nor the learners:
each command imports what it runs (tests/flows/test_cli_startup.py holds it to that).
The temporary Prefect server's lifecycle is flows.prefect_server's."""

from __future__ import annotations

from dashboards.cli import dashboard
from flows.cli import certify_command, generate_command, pipeline_commands, service_commands, store_commands
from flows.cli.errors import validation_line
from flows.cli.session import DEBUG_ENV, app

__all__ = [
    "DEBUG_ENV",
    "app",
    "certify_command",
    "generate_command",
    "pipeline_commands",
    "service_commands",
    "store_commands",
    "validation_line",
]

app.command("dashboard")(dashboard)
