"""The environment defaults every command sets before Prefect loads (flows/environment.py)."""

from __future__ import annotations

import os
import subprocess
import sys

from flows.environment import apply_defaults


def test_a_value_already_set_is_kept():
    environ = {"DO_NOT_TRACK": "0"}
    apply_defaults(environ)
    assert environ["DO_NOT_TRACK"] == "0"
    assert environ["PREFECT_SERVER_ANALYTICS_ENABLED"] == "false"


def test_prefects_client_telemetry_is_off_once_flows_is_imported():
    """Prefect's SDK telemetry is on unless DO_NOT_TRACK says otherwise (its notice appeared
    on a terminal run of generate); importing ``flows`` turns it off before Prefect loads."""
    environ = {k: v for k, v in os.environ.items() if k not in ("DO_NOT_TRACK", "CI", "GITHUB_ACTIONS")}
    probe = "\n".join(
        [
            "import flows",
            "from prefect._internal.analytics.enabled import is_telemetry_enabled",
            "print(is_telemetry_enabled())",
        ]
    )
    done = subprocess.run([sys.executable, "-c", probe], env=environ, capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"
