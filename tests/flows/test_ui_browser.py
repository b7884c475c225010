"""The Prefect UI of the session's real ``prefect server start``, driven by a real headless
Chromium: Deployments -> generate -> Run -> Custom run, a custom campaign typed into the
deployment's form, Submit, and the run followed in the UI until it shows Completed;
``mpc-factory serve`` (the ``served`` fixture) executes it."""

from __future__ import annotations

import re
import time
from pathlib import Path
from urllib.parse import urlsplit

import pytest
import xarray as xr

from tests.browser import launch_chromium, requires_chromium

SCREENSHOTS = Path("/tmp")

#: What the form changes from the deployment's defaults (reactor, 48 scenarios): the
#: small plant, so that the run takes seconds, and a scenario count the default lacks.
CUSTOM = dict(model="van_der_pol", n_scenarios=9, horizon=20)
RUN_TIMEOUT_S = 150

pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(300),
    requires_chromium(),
]


def _field(page, label):
    """One field of the parameter form: the group holding its label."""
    return page.locator("div.group").filter(has=page.get_by_text(label, exact=True)).last


def _shot(page, name):
    path = SCREENSHOTS / f"mpc_prefect_ui_{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path


def _wait_for_final_state(page, timeout_s):
    """The state badge of the flow-run page (next to the run's name) once it is final;
    the page polls the API, no reload needed."""
    final = re.compile(r"^\s*(Completed|Failed|Crashed|Cancelled)\s*$")
    header = page.get_by_role("navigation", name="breadcrumb").locator("xpath=..")
    badge = header.locator('[data-slot="badge"]').filter(has_text=final).first
    badge.wait_for(state="visible", timeout=timeout_s * 1000)
    return badge.inner_text().strip()


def test_a_custom_run_started_from_the_ui_form_completes(served, prefect_server):
    from playwright.sync_api import expect, sync_playwright
    from prefect.client.orchestration import get_client

    root, deployments, process = served
    deployment = deployments["generate/generate"]
    assert deployment.parameters["config"]["model"] != CUSTOM["model"]
    assert deployment.parameters["config"]["n_scenarios"] != CUSTOM["n_scenarios"]
    store = root / "from-ui.zarr"
    ui_url = prefect_server.removesuffix("/api")
    origin = "{0.scheme}://{0.netloc}".format(urlsplit(ui_url))

    page_errors, console_errors, failed_requests, server_errors = [], [], [], []
    started = time.monotonic()
    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.on("pageerror", lambda error: page_errors.append(str(error)))
            page.on("console", lambda msg: console_errors.append(msg.text) if msg.type == "error" else None)
            page.on("requestfailed", lambda request: failed_requests.append(f"{request.url} ({request.failure})"))
            page.on(
                "response",
                lambda response: (
                    server_errors.append(f"{response.status} {response.url}")
                    if response.status >= 500 and response.url.startswith(origin)
                    else None
                ),
            )
            # The UI may greet a first visit with a newsletter dialog; dismiss it whenever it shows.
            page.add_locator_handler(
                page.get_by_role("dialog", name="Join the Prefect Community"),
                lambda dialog: dialog.get_by_role("button", name="Skip").click(),
            )

            page.goto(ui_url + "/")
            page.get_by_role("link", name="Deployments", exact=True).click()
            # By its address: the page also links the flow "generate" by the same name, and
            # the dashboard left behind lists the session's earlier generate runs.
            deployment_link = page.locator(f'a[href$="/deployments/deployment/{deployment.id}"]').first
            expect(deployment_link).to_be_visible(timeout=30_000)
            deployment_link.click()
            page.wait_for_url(re.compile(rf"/deployments/deployment/{deployment.id}"))

            page.get_by_role("button", name="Run", exact=True).click()
            page.get_by_role("menuitem", name="Custom run").click()
            page.wait_for_url(re.compile(rf"/deployments/deployment/{deployment.id}/run"))

            # The plant is a choice of the server's plants; an optional int is a plain
            # number box (empty: the plant's default), with no "int | None" toggle.
            plant = page.get_by_role("button", name="Select Plant")
            expect(plant).to_contain_text(deployment.parameters["config"]["model"], timeout=30_000)
            plant.click()
            page.get_by_role("option", name=CUSTOM["model"], exact=True).click()
            expect(plant).to_contain_text(CUSTOM["model"])
            page.get_by_label("Scenarios (one NLP solve each) (Optional)").fill(str(CUSTOM["n_scenarios"]))
            horizon = _field(page, "Horizon N (steps) (Optional)")
            expect(horizon.get_by_role("tab")).to_have_count(0)
            horizon.get_by_role("spinbutton").fill(str(CUSTOM["horizon"]))
            page.get_by_label("Store (path or URL) (Optional)").fill(str(store))
            _shot(page, "form")

            page.get_by_role("button", name="Submit").click()
            # The toast comes once the server has created the run: over 30 s at load 3-4 once.
            page.get_by_role("button", name="View run").click(timeout=90_000)
            page.wait_for_url(re.compile(r"/runs/flow-run/[0-9a-f-]{36}"))
            flow_run_id = re.search(r"/runs/flow-run/([0-9a-f-]{36})", page.url).group(1)
            submitted = time.monotonic()

            try:
                final = _wait_for_final_state(page, RUN_TIMEOUT_S)
            finally:
                _shot(page, "run")
            finished = time.monotonic()
        finally:
            browser.close()

    print(
        f"UI flow run {flow_run_id}: {final} in the UI {finished - submitted:.1f} s after Submit "
        f"({finished - started:.1f} s in the browser)"
    )
    for kind, items in [
        ("page errors", page_errors),
        ("console errors", console_errors),
        ("failed requests", failed_requests),
        ("server 5xx", server_errors),
    ]:
        if items:
            print(f"{kind} ({len(items)}):", *sorted(set(items)), sep="\n  ")

    with get_client(sync_client=True) as client:
        flow_run = client.read_flow_run(flow_run_id)
    assert str(flow_run.deployment_id) == str(deployment.id)
    config = flow_run.parameters["config"]
    assert {key: config[key] for key in CUSTOM} == CUSTOM, config
    assert config["store"] == str(store), config
    assert final == "Completed" and flow_run.state.is_completed(), (final, flow_run.state)
    # The UI's own failures (an uncaught exception, the API answering 5xx) fail the test;
    # the rest (the UI's blocked analytics calls, 404 probes) is only reported above.
    assert not page_errors, page_errors
    assert not server_errors, server_errors

    ds = xr.open_zarr(str(store))
    assert ds.sizes["scenario"] == CUSTOM["n_scenarios"]
    assert ds.sizes["time"] == CUSTOM["horizon"] + 1
    assert int(ds.status.isin([1, 2]).sum()) == CUSTOM["n_scenarios"]
