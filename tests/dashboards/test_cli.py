"""``dashboard`` as a typer command: registered the way flows/cli.py registers it."""

import signal
import subprocess
import sys
import time
import urllib.request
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
    for flag in ("--port", "--address", "--store-root", "--show", "--export", "--store", "--results"):
        assert flag in result.output
    assert "TCP port" in result.output


def test_compose_command_line_parses():
    sub = get_command(scratch_app()).commands["dashboard"]
    params = sub.make_context("mpc-factory dashboard", ["--port", "5006", "--address", "0.0.0.0"]).params
    assert not params.pop("allow_websocket_origin")  # unset: the dashboard's own origin
    assert [params.pop(name) for name in ("export", "store", "results", "baselines")] == [None] * 4  # serve
    assert not params.pop("model")  # no plant of yours to import
    assert params == {"port": 5006, "address": "0.0.0.0", "store_root": None, "show": False}
    defaults = sub.make_context("mpc-factory dashboard", []).params
    assert defaults["port"] == DASHBOARD_PORT and defaults["address"] == "127.0.0.1"


def test_an_export_of_a_store_that_is_not_there_is_refused_naming_it(tmp_path):
    (tmp_path / "a.zarr").mkdir()
    result = CliRunner().invoke(
        scratch_app(),
        ["dashboard", "--store-root", str(tmp_path), "--export", str(tmp_path / "r.html"), "--store", "b.zarr"],
    )
    assert result.exit_code == 2, result.output
    assert "'b.zarr' is not among" in result.output and not (tmp_path / "r.html").exists()


def test_own_origins_follow_the_bind_address():
    assert cli.own_origins("0.0.0.0", 5006) == ["localhost:5006", "127.0.0.1:5006"]
    assert cli.own_origins("127.0.0.1", 5006) == ["localhost:5006", "127.0.0.1:5006"]
    assert cli.own_origins("10.1.2.3", 80) == ["10.1.2.3:80"]


def test_any_origin_is_refused():
    result = CliRunner().invoke(scratch_app(), ["dashboard", "--allow-websocket-origin", "*"])
    assert result.exit_code == 2 and "--allow-websocket-origin" in result.output


async def _websocket_answer(port: int, origin: str):
    """'upgraded' when the server accepts the websocket handshake from ``origin``, else the
    HTTP status it refused it with."""
    from tornado.httpclient import HTTPClientError, HTTPRequest
    from tornado.websocket import websocket_connect

    request = HTTPRequest(f"ws://127.0.0.1:{port}/ws", headers={"Origin": origin}, request_timeout=30)
    try:
        connection = await websocket_connect(request)
    except HTTPClientError as error:
        return error.code
    connection.close()
    return "upgraded"


def test_dashboard_serves_on_its_port_and_refuses_websockets_of_other_origins(tmp_path):
    """A real ``mpc-factory dashboard`` process: the page loads on the given port, its own
    origin opens the websocket, a page of another origin is refused (HTTP 403)."""
    import asyncio

    from flows.prefect_server import PROGRAMS as BIN
    from flows.prefect_server import free_port, stop_process_group

    port = free_port()
    log_path = tmp_path / "dashboard.log"
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            [str(BIN / "mpc-factory"), "dashboard", "--port", str(port), "--store-root", str(tmp_path)],
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as response:
                    assert response.status == 200
                    break
            except OSError:
                assert process.poll() is None, log_path.read_text()
                assert time.monotonic() < deadline, log_path.read_text()
                time.sleep(0.5)
        assert asyncio.run(_websocket_answer(port, f"http://localhost:{port}")) == "upgraded"
        assert asyncio.run(_websocket_answer(port, f"http://127.0.0.1:{port}")) == "upgraded"
        assert asyncio.run(_websocket_answer(port, f"http://evil.example:{port}")) == 403
        assert asyncio.run(_websocket_answer(port, "http://localhost:1")) == 403
    finally:
        stop_process_group(process, signal.SIGINT, timeout=20)
    assert str(tmp_path) in log_path.read_text()


def test_the_dashboard_page_is_the_app(monkeypatch, half_solved):
    """What one browser session gets is the campaign app over the given store root: its
    campaign selector lists the root's store and the page shows that campaign; the server
    binds loopback with its own origins."""
    import panel as pn

    root, _store = half_solved
    calls = []
    monkeypatch.setattr(pn, "serve", lambda panels, **kwargs: calls.append((panels, kwargs)))
    result = CliRunner().invoke(scratch_app(), ["dashboard", "--store-root", str(root), "--port", "5123"])
    assert result.exit_code == 0, result.output
    ((panels, kwargs),) = calls
    page = panels()
    (campaign,) = [select for select in page.select(pn.widgets.Select) if select.name == "Campaign"]
    assert campaign.options == ["vdp_half.zarr"] and campaign.value == "vdp_half.zarr"
    headings = [pane.object for pane in page.select(pn.pane.Markdown) if isinstance(pane.object, str)]
    assert any("Campaign vdp_half" in text for text in headings), headings
    assert (kwargs["address"], kwargs["port"]) == ("127.0.0.1", 5123)
    assert set(kwargs["websocket_origin"]) == set(cli.own_origins("127.0.0.1", 5123))


def test_importing_the_command_does_not_import_panel():
    code = "import sys, dashboards.cli; assert 'panel' not in sys.modules, 'panel imported'"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
