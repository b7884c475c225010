"""The environment defaults of every command and flow, set in one place.

Prefect reads its settings once, when ``prefect`` is first imported, and Dask its
config when ``dask`` is: a variable set after that changes nothing (a startup deadline
set later stayed Prefect's 20 s).  ``flows/__init__.py`` calls :func:`apply_defaults`,
so importing anything of ``flows`` (the CLI, a flow, a deployment) sets them before
either library loads.  A value already in the environment is kept: the user's wins.
"""

from __future__ import annotations

import os

#: Seconds a temporary Prefect server gets to answer its health check.  A cold first
#: start (new database, every module compiled from source) took 19 to 33 s on a loaded
#: 2-core machine, a warm one 9 to 14 s (benchmarks/server_start.py); Prefect's own default is 20 s.
STARTUP_TIMEOUT_ENV = "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"
DEFAULT_STARTUP_TIMEOUT = "120"

DEFAULTS = {
    # No telemetry, the server's nor the client's: there may be no network, a run must not
    # wait for one, and nothing leaves the machine unless its user asks.
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "DO_NOT_TRACK": "1",
    # Dask's per-worker INFO lines would bury the progress bar.
    "DASK_LOGGING__DISTRIBUTED": "warning",
    STARTUP_TIMEOUT_ENV: DEFAULT_STARTUP_TIMEOUT,
}


class InvalidSetting(ValueError):
    """An environment setting outside its allowed range."""


def apply_defaults(environ=os.environ) -> None:
    """Set each default that ``environ`` does not already hold."""
    for name, value in DEFAULTS.items():
        environ.setdefault(name, value)
