"""The dashboard served as a real process and its static export, read by a real headless
Chromium: every view renders from stores and results made here, widget changes change
what is drawn (read back from the page's Bokeh document), the console stays clean.

Screenshots are kept under pytest's temporary directory (``dashboard-screenshots``;
pytest keeps the last three runs), one per view and per widget change."""

import os
import re
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from flows.prefect_server import free_port
from storage.baselines import baselines_url, open_baselines
from tasks.solving import solve_chunk
from tests.browser import launch_chromium, requires_chromium

from .conftest import make_half_solved_store

ROOT = Path(__file__).resolve().parents[2]

pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(240),
    requires_chromium(),
]

# The newest model of a name in the page's Bokeh documents (a redrawn figure may
# linger in the document for a moment beside its replacement; model ids grow).
NEWEST = """(name) => {
  let best = null, bestId = -1;
  for (const doc of Bokeh.documents) {
    for (const model of doc._all_models.values()) {
      if (model.name !== name) continue;
      const id = parseInt(String(model.id).replace(/[^0-9]/g, ""), 10);
      if (id > bestId) { best = model; bestId = id; }
    }
  }
  return best;
}"""
# A source's columns by its name: the data drawn. (NEWEST is put in with str.replace, not a format
# string, where every JavaScript brace would need doubling.)
READ_SOURCE = """(name) => {
  const model = (NEWEST)(name);
  if (model == null) return null;
  const data = model.data;
  const keys = data instanceof Map ? [...data.keys()] : Object.keys(data);
  const column = (k) => Array.from(data instanceof Map ? data.get(k) : data[k]);
  return Object.fromEntries(keys.map((k) => [k, column(k)]));
}""".replace("NEWEST", NEWEST)
READ_MODEL = """([name, attribute]) => {
  const model = (NEWEST)(name);
  return model == null ? null : model[attribute];
}""".replace("NEWEST", NEWEST)
COUNT = """(name) => {
  let n = 0;
  for (const doc of Bokeh.documents) for (const m of doc._all_models.values()) if (m.name === name) n++;
  return n;
}"""
SELECT_ROW = """([name, row]) => {
  const model = (NEWEST)(name);
  if (model == null) return false;
  model.selected.indices = [row];
  return true;
}""".replace("NEWEST", NEWEST)


@pytest.fixture(scope="module")
def screenshots(tmp_path_factory):
    path = tmp_path_factory.getbasetemp() / "dashboard-screenshots"
    path.mkdir(exist_ok=True)
    return path


@pytest.fixture
def served(tmp_path, baselines_root):
    """The factory root (stores, results, a baselines stage) plus a half-solved campaign, served."""
    source, _records, _baselines = baselines_root
    root = tmp_path / "root"
    shutil.copytree(source, root)
    store = make_half_solved_store(root / "vdp_live.zarr")
    port = free_port()
    log = open(tmp_path / "dashboard.log", "w+")
    process = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import typer; from dashboards.cli import dashboard; typer.run(dashboard)",
            "--port",
            str(port),
            "--store-root",
            str(root),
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


def watch(page):
    """Console errors, page errors and requests that leave the machine."""
    problems = {"errors": [], "outside": [], "failed": []}
    page.on("console", lambda m: problems["errors"].append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda error: problems["errors"].append(str(error)))
    page.on("requestfailed", lambda request: problems["failed"].append(request.url))
    local = ("file:", "data:", "blob:", "http://127.0.0.1", "ws://127.0.0.1", "about:")
    page.on("request", lambda r: None if r.url.startswith(local) else problems["outside"].append(r.url))
    return problems


def wait_for_source(page, name, predicate, timeout=15.0):
    deadline = time.monotonic() + timeout
    while True:
        value = page.evaluate(READ_SOURCE, name)
        if value is not None and predicate(value):
            return value
        assert time.monotonic() < deadline, f"{name}: not as expected in {timeout} s, last {value}"
        page.wait_for_timeout(200)


def open_tab(page, name):
    page.get_by_role("tab", name=name).click() if page.get_by_role("tab", name=name).count() else page.get_by_text(
        name, exact=True
    ).first.click()


def test_every_view_renders_and_follows_its_widgets(served, screenshots):
    from playwright.sync_api import expect, sync_playwright

    url, root, store = served
    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            problems = watch(page)
            page.goto(url)

            # Campaign: the session opens on the training campaign; then the live store,
            # then its second chunk solved (Refresh).
            expect(page.get_by_text("Campaign train")).to_be_visible(timeout=30_000)
            page.get_by_label("Campaign").select_option("vdp_live.zarr")
            expect(page.get_by_text("3 / 6 solved (50 %), 1 / 2 chunks done")).to_be_visible(timeout=15_000)
            expect(status_row(page, "pending")).to_have_text(re.compile(r"^\s*pending\s+3\s*$"))
            expect(page.locator("img")).to_have_count(5)  # CDF, iterations, inputs, dispersion, trajectories
            page.screenshot(path=str(screenshots / "campaign.png"), full_page=True)
            solve_chunk(store.url, 1)
            page.get_by_role("button", name="Refresh").click()
            expect(page.get_by_text("6 / 6 solved (100 %), 2 / 2 chunks done")).to_be_visible(timeout=15_000)

            # Trajectory explorer on the training campaign.
            page.get_by_label("Campaign").select_option("stores/train.zarr")
            expect(page.get_by_text("Campaign train")).to_be_visible(timeout=15_000)
            open_tab(page, "Trajectory explorer")
            expect(page.get_by_text("Scenario 0 (solved)")).to_be_visible(timeout=15_000)
            first = wait_for_source(page, "trajectory_y", lambda d: len(d["t"]) == 21)
            page.screenshot(path=str(screenshots / "explorer.png"), full_page=True)
            scenario = page.get_by_label("Scenario id")
            scenario.fill("3")
            scenario.press("Enter")
            expect(page.get_by_text("Scenario 3 (solved)")).to_be_visible(timeout=15_000)
            third = wait_for_source(page, "trajectory_y", lambda d: d["position"] != first["position"])
            assert third["position"][0] != first["position"][0], "another scenario's initial output"
            for label, value in (("Observation window M", "2"), ("Harvested samples m", "4")):
                field = page.get_by_label(label)
                field.fill(value)
                field.press("Enter")
            harvested = wait_for_source(page, "harvested_u", lambda d: len(d["t"]) == 4)
            assert harvested["t"] == pytest.approx([0.2, 0.3, 0.4, 0.5])
            assert page.evaluate(READ_MODEL, ["window_y", "right"]) == pytest.approx(0.2)
            page.screenshot(path=str(screenshots / "explorer_M2_m4.png"), full_page=True)
            assert page.evaluate(COUNT, "trajectory_y") == 1, "figures redrawn in place, not stacked up"
            # A selection on the parameter scatter (what a tap makes) chooses the scenario.
            assert page.evaluate(SELECT_ROW, ["parameter_scatter", 7])
            expect(page.get_by_text("Scenario 7 (solved)")).to_be_visible(timeout=15_000)
            expect(scenario).to_have_value("7")

            # Learning: a cell change redraws the confusion matrices and the scores.
            open_tab(page, "Learning")
            expect(page.get_by_text("Cell M = 2, m = 6, n_q = 12")).to_be_visible(timeout=15_000)
            image = page.locator("img").first
            before = image.get_attribute("src")
            wait_for_source(page, "accuracy_test_accuracy", lambda d: d["m"] == [3, 6])
            page.screenshot(path=str(screenshots / "learning.png"), full_page=True)
            page.get_by_label("m", exact=True).select_option("3")
            expect(page.get_by_text("Cell M = 2, m = 3, n_q = 12")).to_be_visible(timeout=15_000)
            expect(image).not_to_have_attribute("src", before)

            # Trade-off: the metric changes the heat map, the cell the per-scenario costs.
            open_tab(page, "Trade-off")
            expect(page.get_by_text("Cell M = 2, m = 6, n_q = 12")).to_be_visible(timeout=15_000)
            ratio = wait_for_source(page, "heat_map", lambda d: len(d["value"]) == 4)
            costs = wait_for_source(page, "costs_J_learned", lambda d: len(d["cost"]) == 8)
            page.screenshot(path=str(screenshots / "tradeoff.png"), full_page=True)
            page.get_by_label("Metric").select_option("test_accuracy")
            accuracy = wait_for_source(page, "heat_map", lambda d: d["value"] != ratio["value"])
            assert all(0.0 <= v <= 1.0 for v in accuracy["value"])
            page.get_by_label("M", exact=True).select_option("4")
            expect(page.get_by_text("Cell M = 4, m = 6, n_q = 12")).to_be_visible(timeout=15_000)
            wait_for_source(page, "costs_J_learned", lambda d: d["cost"] != costs["cost"])

            # Controllers: every controller of baselines.zarr with its numbers, and the
            # closed loops of the scenario chosen, one line per controller.
            open_tab(page, "Controllers")
            check_controllers_view(page, baselines_ds(root))
            page.screenshot(path=str(screenshots / "controllers.png"), full_page=True)
            assert page.evaluate(SELECT_ROW, ["scenario_gaps", 3 + 8])  # a tap: the second controller, scenario 3
            wait_for_source(page, "closed_loop_y_position", lambda d: d["ideal replay"] == stored_loop(root, 3))
            page.screenshot(path=str(screenshots / "controllers_scenario3.png"), full_page=True)

            assert not problems["errors"], problems["errors"]
            assert not problems["failed"] and not problems["outside"], problems
            assert_local_stylesheets(page)
        finally:
            browser.close()


def baselines_ds(root):
    return open_baselines(baselines_url(root / "baselines"))


def stored_loop(root, scenario, controller="ideal replay", variable="y"):
    ds = baselines_ds(root)
    return [float(v) for v in ds[variable].sel(controller=controller, validation_scenario=scenario).values[:, 0]]


def check_controllers_view(page, ds):
    """Every controller of the Dataset is a row with its mean J; the overlay draws each
    controller's stored closed loop of the first validation scenario."""
    import numpy as np
    from playwright.sync_api import expect

    names = [str(n) for n in ds["controller"].values]
    for name in names:
        mean = float(np.mean(ds["cost"].sel(controller=name).values))
        row = page.locator("tr").filter(has=page.get_by_role("cell", name=f"\u25a0 {name}", exact=True)).first
        expect(row).to_contain_text(f"{mean:.4g}", timeout=15_000)
    first = int(ds["validation_scenario"].values[0])
    drawn = wait_for_source(page, "closed_loop_y_position", lambda d: len(d["t"]) == ds.sizes["time"])
    assert set(drawn) == {"t", *names}, "one line per controller"
    for name in names:
        stored = ds["y"].sel(controller=name, validation_scenario=first).values[:, 0]
        assert drawn[name] == pytest.approx([float(v) for v in stored])
    gap_time = wait_for_source(page, "controllers_gap_time", lambda d: len(d["controller"]) == len(names))
    assert gap_time["controller"] == names


def assert_local_stylesheets(page):
    """Every stylesheet the page's Bokeh documents link is served from here (or inline)."""
    urls = page.evaluate(
        """() => [...Bokeh.documents].flatMap((doc) => [...doc._all_models.values()])
            .flatMap((m) => m.stylesheets || []).map((s) => (s && s.url) || "").filter((u) => u)"""
    )
    outside = sorted({u for u in urls if u.startswith(("http:", "https:", "//")) and "127.0.0.1" not in u})
    assert not outside, outside


def test_the_export_opens_without_a_server_and_shows_every_view(baselines_root, tmp_path, screenshots):
    """``mpc-factory dashboard --export``: one HTML file, opened from disk with every
    request off the machine refused; each tab shows its view."""
    from playwright.sync_api import expect, sync_playwright
    from typer.testing import CliRunner

    from tests.dashboards.test_cli import scratch_app

    root, _records, _baselines = baselines_root
    path = tmp_path / "report.html"
    result = CliRunner().invoke(
        scratch_app(), ["dashboard", "--store-root", str(root), "--export", str(path), "--store", "stores/train.zarr"]
    )
    assert result.exit_code == 0, result.output
    assert path.is_file() and f"written to {path}" in result.output
    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            problems = watch(page)
            page.goto(path.as_uri())
            expect(page.get_by_text("Campaign train")).to_be_visible(timeout=30_000)
            expect(page.get_by_text("16 / 16 solved (100 %), 2 / 2 chunks done")).to_be_visible()
            expect(page.locator("img")).to_have_count(5 + 1 + 1)  # every tab is in the page
            page.screenshot(path=str(screenshots / "export_campaign.png"), full_page=True)
            for tab, text, source in (
                ("Trajectory explorer", "Scenario 0 (solved)", "trajectory_y"),
                ("Learning", "Cell M = 2, m = 6, n_q = 12", "accuracy_test_accuracy"),
                ("Trade-off", "Cell M = 2, m = 6, n_q = 12", "heat_map"),
            ):
                open_tab(page, tab)
                expect(page.get_by_text(text).first).to_be_visible(timeout=10_000)
                assert page.evaluate(READ_SOURCE, source), f"{tab}: {source} not drawn"
                page.screenshot(path=str(screenshots / f"export_{tab.split()[0].lower()}.png"), full_page=True)
            open_tab(page, "Controllers")
            check_controllers_view(page, baselines_ds(root))
            page.screenshot(path=str(screenshots / "export_controllers.png"), full_page=True)
            assert not problems["errors"], problems["errors"]
            assert not problems["failed"] and not problems["outside"], problems
        finally:
            browser.close()
