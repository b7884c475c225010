"""Measure the fault table of docs/reliability.md with real processes and real signals.

    .venv/bin/python scripts/fault_probe.py [ROW ...]      # rows: sigint sigterm sigkill lease serve

Each row runs ``mpc-factory generate`` (van der Pol, 200 scenarios, horizon 60, chunks of
2, 2 workers, its own temporary Prefect server) or ``mpc-factory serve``, injects the
fault once some chunks are written, and prints one line: how long the process took to
stop, what it left running, then, after the same command ran again to resume, how many
scenarios were lost (still pending, or different from a clean run) or solved twice
(committed before the fault and re-solved by the resume). The clean run is the same
campaign solved chunk by chunk in this process.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import xarray as xr
import zarr

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.processes import (
    alive,
    alive_in_group,
    descendants,
    servers_on,
    written,
)
from tests.processes import store_status as status
from tests.processes import temporary_server_environment as environment

BIN = Path(sys.executable).parent
CAMPAIGN = dict(model="van_der_pol", n_scenarios=200, seed=1, horizon=60)
CHUNK, FAULT_AFTER = 2, 10  # scenarios written before the fault


def command(store, n_scenarios=CAMPAIGN["n_scenarios"]) -> list[str]:
    return [
        str(BIN / "mpc-factory"),
        "generate",
        "--store",
        str(store),
        "--model",
        CAMPAIGN["model"],
        "--n-scenarios",
        str(n_scenarios),
        "--seed",
        str(CAMPAIGN["seed"]),
        "--horizon",
        str(CAMPAIGN["horizon"]),
        "--chunk-size",
        str(CHUNK),
        "--workers",
        "2",
    ]


def solve_times(store) -> np.ndarray:
    return np.asarray(zarr.open_group(str(store), mode="r")["solve_time"][:])


def comparable(store) -> xr.Dataset:
    ds = xr.open_zarr(str(store), zarr_format=3).drop_vars("solve_time").load()
    ds.attrs.pop("chunk_size", None)
    return ds


def clean_store(path, n_scenarios=CAMPAIGN["n_scenarios"]) -> Path:
    from flows.config import GenerateConfig
    from storage.store import TrajectoryStore
    from tasks.solving import solve_chunk

    store = TrajectoryStore.create(
        str(path),
        GenerateConfig(**{**CAMPAIGN, "n_scenarios": n_scenarios}, store=str(path)).campaign,
        chunk_size=CHUNK,
    )
    for chunk in range(store.n_chunks):
        solve_chunk(str(path), chunk)
    return path


def wait_written(store, process, at_least, log, timeout=300.0) -> None:
    deadline = time.monotonic() + timeout
    while written(store) < at_least:
        if process.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"no fault injected: {Path(log).read_text()[-2000:]}")
        time.sleep(0.05)


def leftovers(process, log_text, tree=()) -> list[int]:
    """What the stopped run left alive: its process group, the processes it had started
    (``tree``, taken before the fault) and its temporary server."""
    time.sleep(2.0)  # processes on their way out get two seconds
    left = alive_in_group(process.pid) + alive(tree)
    port = re.search(r"temporary server on http://127.0.0.1:(\d+)", log_text)
    if port:
        left += servers_on(port.group(1))
    return sorted(set(left))


def resume_and_count(store, clean, env) -> dict:
    """Run the same command again; scenarios lost and solved twice."""
    before_status, before_times = status(store), solve_times(store)
    committed = np.flatnonzero(before_status != 0)
    started = time.monotonic()
    resumed = subprocess.run(command(store), env=env, capture_output=True, text=True, timeout=900)
    after_status, after_times = status(store), solve_times(store)
    identical = True
    try:
        xr.testing.assert_identical(comparable(store), comparable(clean))
    except AssertionError:
        identical = False
    return {
        "resume_exit": resumed.returncode,
        "resume_s": round(time.monotonic() - started, 1),
        "pending_at_fault": int(np.sum(before_status == 0)),
        "lost": int(np.sum(after_status == 0)),
        "solved_twice": int(np.sum(after_times[committed] != before_times[committed])),
        "identical_to_clean": identical,
    }


def signal_row(name: str, fault, clean, work: Path) -> dict:
    store, home, log = work / f"{name}.zarr", work / f"{name}-home", work / f"{name}.log"
    env = environment(home)
    with open(log, "w") as out:
        process = subprocess.Popen(
            command(store), env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
        )
    wait_written(store, process, FAULT_AFTER, log)
    at_fault = written(store)
    tree = descendants(process.pid)
    signalled = time.monotonic()
    fault(process)
    process.wait(timeout=300)
    stop_s = time.monotonic() - signalled
    text = log.read_text()
    left = leftovers(process, text, tree)
    for pid in left:  # what this probe started, by pid
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    states = flow_run_states(home)
    row = {
        "fault": name,
        "written_at_fault": at_fault,
        "exit": process.returncode,
        "stop_s": round(stop_s, 1),
        "left_running": len(left),
        "flow_run_states": states,
        "last_line": text.strip().splitlines()[-1][:160] if text.strip() else "",
    }
    row.update(resume_and_count(store, clean, env))
    row["flow_run_states_after_resume"] = flow_run_states(home)
    return row


def flow_run_states(home) -> list[str]:
    import sqlite3

    try:
        with sqlite3.connect(Path(home) / "prefect.db") as db:
            return sorted(row[0] for row in db.execute("select state_type from flow_run"))
    except sqlite3.Error:
        return []


def lease_row(clean, work: Path) -> dict:
    """Two ``generate`` of one store started 3 s apart (each with its own temporary
    server, so both reach the lease at about the same time)."""
    store = work / "lease.zarr"
    runs = []
    for index in (1, 2):
        log = open(work / f"lease-{index}.log", "w")
        runs.append(
            (
                subprocess.Popen(
                    command(store),
                    env=environment(work / f"lease-home-{index}"),
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                ),
                log,
            )
        )
        time.sleep(3.0)
    started = time.monotonic()
    ends = []
    while any(p.poll() is None for p, _ in runs):
        for i, (p, _) in enumerate(runs):
            if p.poll() is not None and i not in [e[0] for e in ends]:
                ends.append((i, p.returncode, round(time.monotonic() - started, 1)))
        time.sleep(0.1)
    for i, (p, log) in enumerate(runs):
        log.close()
        if i not in [e[0] for e in ends]:
            ends.append((i, p.returncode, round(time.monotonic() - started, 1)))
    loser = [i for i, (p, _) in enumerate(runs) if p.returncode != 0]
    message = ""
    if loser:
        lines = (work / f"lease-{loser[0] + 1}.log").read_text().strip().splitlines()
        message = next((line for line in lines if "in use by" in line), lines[-1] if lines else "")
    identical = True
    try:
        xr.testing.assert_identical(comparable(store), comparable(clean))
    except AssertionError:
        identical = False
    return {
        "fault": "two concurrent generate on one store",
        "exits": [p.returncode for p, _ in runs],
        "ended_at_s": ends,
        "refusal": message[:300],
        "lost": int(np.sum(status(store) == 0)),
        "identical_to_clean": identical,
    }


def _served_deployment(process: subprocess.Popen, log: Path):
    """The generate deployment, once ``mpc-factory serve`` has registered it."""
    from prefect.client.orchestration import get_client

    deadline = time.monotonic() + 180
    while True:
        try:
            with get_client(sync_client=True) as client:
                return client.read_deployment_by_name("generate/generate")
        except Exception:
            if time.monotonic() > deadline or process.poll() is not None:
                raise RuntimeError(log.read_text()[-2000:]) from None
            time.sleep(0.5)


def _stop_serve(process: subprocess.Popen, how: str, row: dict) -> None:
    """Signal ``serve`` as ``how`` says and wait for it: its exit code and stop time in ``row``."""
    signalled = time.monotonic()
    if how == "SIGINT":
        os.killpg(process.pid, signal.SIGINT)
    else:
        os.kill(process.pid, signal.SIGTERM)
    try:
        process.wait(timeout=120)
    except subprocess.TimeoutExpired:
        row["note"] = "still running 120 s after the signal"
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    row.update(exit=process.returncode, stop_s=round(time.monotonic() - signalled, 1))


def _reap_leftovers(process: subprocess.Popen, tree, row: dict) -> None:
    """Record which of serve's descendants outlived it, then kill them."""
    left = leftovers(process, "", tree)
    row["left_running"] = len(left)
    row["left_commands"] = [
        " ".join((Path("/proc") / str(p) / "cmdline").read_bytes().decode(errors="replace").split("\0"))[:120]
        for p in left
        if (Path("/proc") / str(p)).exists()
    ]
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def serve_row(how: str, with_run: bool, work: Path) -> dict:
    """``mpc-factory serve`` on a real Prefect server, stopped by ``how``; with_run: while a
    generate deployment run is solving."""
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from flows.prefect_server import TemporaryServer

    tag = f"serve-{how}-{'run' if with_run else 'idle'}"
    home = work / f"{tag}-home"
    home.mkdir()
    with TemporaryServer(home, services=True, ui=True, log_path=work / f"{tag}-server.log", stop_timeout=20) as server:
        env = {**environment(home), "PREFECT_API_URL": server.api_url, "MPC_FACTORY_STORE_ROOT": str(work / tag)}
        log = work / f"{tag}.log"
        with open(log, "w") as out:
            process = subprocess.Popen(
                [str(BIN / "mpc-factory"), "serve", "--workers", "2"],
                env=env,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        with temporary_settings(updates={PREFECT_API_URL: server.api_url}):
            deployment = _served_deployment(process, log)
            row = {"fault": f"serve, {how}" + (", a generate run in flight" if with_run else ", idle")}
            store = work / tag / "served.zarr"
            flow_run_id = None
            if with_run:
                from prefect.deployments import run_deployment

                config = dict(deployment.parameters["config"])
                config.update(**CAMPAIGN, store=str(store), chunk_size=CHUNK, workers=2)
                flow_run_id = run_deployment("generate/generate", parameters={"config": config}, timeout=0).id
                wait_written(store, process, FAULT_AFTER, log)
                row["written_at_fault"] = written(store)
            tree = descendants(process.pid)
            _stop_serve(process, how, row)
            _reap_leftovers(process, tree, row)
            if flow_run_id is not None:
                time.sleep(3)
                with get_client(sync_client=True) as client:
                    row["flow_run_state"] = client.read_flow_run(flow_run_id).state.type.value
                row["pending_after"] = int(np.sum(status(store) == 0))
            row["last_line"] = (log.read_text().strip().splitlines() or [""])[-1][:160]
            return row


def main(rows: list[str]) -> None:
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    work = Path(tempfile.mkdtemp(prefix="fault-probe-"))
    clean = (
        clean_store(work / "clean.zarr")
        if set(rows) & {"sigint", "sigterm", "sigkill", "sigkill-group", "lease"}
        else None
    )
    faults = {
        "sigint": ("SIGINT to the process group (Ctrl-C)", lambda p: os.killpg(p.pid, signal.SIGINT)),
        "sigterm": ("SIGTERM to the CLI process", lambda p: os.kill(p.pid, signal.SIGTERM)),
        "sigkill": ("SIGKILL of the CLI process only", lambda p: os.kill(p.pid, signal.SIGKILL)),
        "sigkill-group": ("SIGKILL of the process group", lambda p: os.killpg(p.pid, signal.SIGKILL)),
    }
    for row in rows:
        if row in faults:
            result = signal_row(faults[row][0], faults[row][1], clean, work)
        elif row == "lease":
            result = lease_row(clean, work)
        elif row.startswith("serve"):  # serve-SIGINT-idle, serve-SIGTERM-run, ...
            _, how, mode = row.split("-")
            result = serve_row(how, mode == "run", work)
        else:
            raise SystemExit(f"unknown row {row!r}")
        print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main(
        sys.argv[1:]
        or [
            "sigint",
            "sigterm",
            "sigkill",
            "sigkill-group",
            "lease",
            "serve-SIGINT-idle",
            "serve-SIGTERM-idle",
            "serve-SIGINT-run",
            "serve-SIGTERM-run",
        ]
    )
