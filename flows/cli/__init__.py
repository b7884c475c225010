"""The ``mpc-factory`` command line, one module per concern: the application and the
state of one invocation (``session``), errors and exit codes (``errors``), signals
(``signals``), config layering (``layering``), the options commands share
(``options``), the closing tables (``tables``), and the commands (``store_commands``,
``generate_command``, ``pipeline_commands``; ``serve`` and ``dashboard`` come from
flows.deployments and dashboards.cli).  The temporary Prefect server's lifecycle is
flows.prefect_server's."""

from __future__ import annotations

import sys

from flows.cli import certify_command, generate_command, pipeline_commands, store_commands
from flows.cli.errors import validation_line
from flows.cli.session import DEBUG_ENV, app

__all__ = [
    "DEBUG_ENV",
    "app",
    "certify_command",
    "generate_command",
    "pipeline_commands",
    "store_commands",
    "validation_line",
]


def _register_service_commands() -> None:
    from dashboards.cli import dashboard

    # flows.deployments imports every flow (prefect, dask, skops: most of the dashboard's
    # start-up time); `mpc-factory dashboard` needs none of them.
    if sys.argv[1:2] != ["dashboard"]:
        from flows.deployments import serve_command

        app.command("serve")(serve_command)
    app.command("dashboard")(dashboard)


_register_service_commands()
