"""``dashboard`` as a typer command: registered the way flows/cli.py registers it."""

import subprocess
import sys
from pathlib import Path

import typer
from typer.main import get_command
from typer.testing import CliRunner

from dashboards import cli
from flows.deploy_settings import DASHBOARD_PORT

ROOT = Path(__file__).resolve().parents[2]


def scratch_app() -> typer.Typer:
    app = typer.Typer()
    app.command("dashboard")(cli.dashboard)

    @app.command("other")
    def other() -> None:  # a second command, so "dashboard" is a subcommand as in flows.cli
        pass

    return app


def test_dashboard_registers_as_a_typer_command_with_documented_options():
    result = CliRunner().invoke(scratch_app(), ["dashboard", "--help"])
    assert result.exit_code == 0, result.output
    for flag in ("--port", "--address", "--store-root", "--show"):
        assert flag in result.output
    assert "TCP port" in result.output


def test_compose_command_line_parses():
    sub = get_command(scratch_app()).commands["dashboard"]
    params = sub.make_context("mpc-factory dashboard", ["--port", "5006", "--address", "0.0.0.0"]).params
    assert params == {"port": 5006, "address": "0.0.0.0", "store_root": None, "show": False}
    defaults = sub.make_context("mpc-factory dashboard", []).params
    assert defaults["port"] == DASHBOARD_PORT and defaults["address"] == "127.0.0.1"


def test_dashboard_serves_the_app_on_the_given_port_for_any_origin(monkeypatch, tmp_path):
    import panel as pn

    calls = []
    monkeypatch.setattr(pn, "serve", lambda panels, **kwargs: calls.append((panels, kwargs)))
    result = CliRunner().invoke(
        scratch_app(), ["dashboard", "--port", "5123", "--store-root", str(tmp_path)]
    )
    assert result.exit_code == 0, result.output
    (panels, kwargs), = calls
    assert kwargs["port"] == 5123 and kwargs["address"] == "127.0.0.1"
    assert kwargs["show"] is False
    assert kwargs["websocket_origin"] == ["*"]
    layout = panels()  # what one browser session gets
    assert isinstance(layout, pn.viewable.Viewable)
    assert str(tmp_path) in result.output


def test_importing_the_command_does_not_import_panel():
    code = "import sys, dashboards.cli; assert 'panel' not in sys.modules, 'panel imported'"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
