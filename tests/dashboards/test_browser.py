"""The dashboard served as a real process, read by a real headless Chromium."""

import os
import re
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from storage.store import TrajectoryStore
from tasks.solving import solve_chunk

from .conftest import make_half_solved_store

from tests.browser import launch_chromium, requires_chromium
from tests.prefect_server import free_port

ROOT = Path(__file__).resolve().parents[2]
SCREENSHOT = Path("/tmp/mpc_dashboard.png")

pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(180),
    requires_chromium(),
]


@pytest.fixture
def served(tmp_path):
    """A store root with one half-solved campaign and the dashboard serving it."""
    root = tmp_path / "stores"
    root.mkdir()
    store = make_half_solved_store(root / "vdp_browser.zarr")
    port = free_port()
    log = open(tmp_path / "dashboard.log", "w+")
    process = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import typer; from dashboards.cli import dashboard; typer.run(dashboard)",
            "--port", str(port), "--store-root", str(root),
        ],
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false"},
    )
    url = f"http://127.0.0.1:{port}/"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert process.poll() is None, f"dashboard exited: {log.seek(0) or log.read()}"
            try:
                with urllib.request.urlopen(url, timeout=5) as response:
                    if response.status == 200:
                        break
            except OSError:
                pass
            assert time.monotonic() < deadline, f"dashboard not up in 60 s: {log.seek(0) or log.read()}"
            time.sleep(0.3)
        yield url, root, store
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        log.close()


def status_row(page, meaning):
    return page.locator("tr").filter(has=page.get_by_role("cell", name=meaning, exact=True))


def test_dashboard_shows_campaign_and_follows_the_store(served):
    from playwright.sync_api import expect, sync_playwright

    url, root, store = served
    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            failed = []
            page.on("requestfailed", lambda request: failed.append(request.url))
            errors = []
            page.on("pageerror", lambda error: errors.append(str(error)))
            page.goto(url)

            expect(page.get_by_text("Campaign vdp_browser")).to_be_visible(timeout=30_000)
            expect(page.get_by_text("3 / 6 solved (50 %)")).to_be_visible()
            expect(status_row(page, "solved")).to_have_text(re.compile(r"^\s*solved\s+3\s*$"))
            expect(status_row(page, "pending")).to_have_text(re.compile(r"^\s*pending\s+3\s*$"))
            expect(page.locator("img")).to_have_count(4)  # the four matplotlib views
            page.screenshot(path=str(SCREENSHOT), full_page=True)

            # The second chunk is solved; the Refresh button re-reads the store.
            solve_chunk(store.url, 1)
            page.get_by_role("button", name="Refresh").click()
            expect(page.get_by_text("6 / 6 solved (100 %)")).to_be_visible(timeout=15_000)
            expect(status_row(page, "solved")).to_have_text(re.compile(r"^\s*solved\s+6\s*$"))
            expect(status_row(page, "pending")).to_have_text(re.compile(r"^\s*pending\s+0\s*$"))

            # A new store appears in the selector by itself (the periodic refresh).
            TrajectoryStore.create(str(root / "vdp_new.zarr"), store.spec, chunk_size=3)
            expect(page.locator("select option", has_text="vdp_new.zarr")).to_have_count(
                1, timeout=20_000
            )
            assert not errors, errors
            assert not failed, f"requests failed (external resources?): {failed}"
        finally:
            browser.close()
