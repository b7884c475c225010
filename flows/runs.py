"""Runs that died: every flow run of this project names its process, and a run left
``Running`` whose process is gone is marked ``Crashed``.

A run killed with SIGKILL (or whose machine went down) cannot tell the Prefect server
how it ended, so it stayed ``Running`` forever.  Each project flow labels its run, as it
starts, with the host, pid and start time of the process executing it
(:func:`label_this_run`).  :func:`reconcile` (called by every flow command once its
Prefect API answers, and by ``serve`` as it starts) reads the project's ``Running`` runs
and marks ``Crashed``, with a message, those whose process on this host no longer exists
(a pid now used by another process counts as gone: its start time differs).  Runs of
another host are left alone: from here nothing tells whether their process lives.

The run that resumes a store links to the run before it: the store's lease names the
flow run that held it (``storage.lease``), and the resuming generate run labels itself
``mpc-factory.resumes`` with that id (:func:`link_resumed`).
"""

from __future__ import annotations

import datetime as dt
import os
import socket
from collections.abc import Callable
from typing import Any

import psutil

HOST, PID, STARTED = "mpc-factory.host", "mpc-factory.pid", "mpc-factory.process-started"
RESUMES = "mpc-factory.resumes"

#: The flows whose runs this project reconciles (the names of their @flow decorators).
PROJECT_FLOWS = ("generate", "generate-nightly", "sweep", "reproduce", "aggregate", "baselines")

#: Seconds two readings of one process's start time may differ by.
START_TOLERANCE = 1.0


def process_labels(pid: int | None = None) -> dict[str, str]:
    """The labels naming process ``pid`` (default: this one) on this host."""
    process = psutil.Process(pid or os.getpid())
    return {HOST: socket.gethostname(), PID: str(process.pid), STARTED: f"{process.create_time():.3f}"}


def current_run_id():
    """The id of the flow run this code runs in, or None outside a flow."""
    from prefect.context import FlowRunContext

    context = FlowRunContext.get()
    return None if context is None or context.flow_run is None else context.flow_run.id


def _label(labels: dict[str, str]) -> None:
    from prefect.client.orchestration import get_client

    run_id = current_run_id()
    if run_id is None:
        return
    with get_client(sync_client=True) as client:
        client.update_flow_run_labels(run_id, labels)


def label_this_run() -> None:
    """Label the current flow run with this process (a no-op outside a flow)."""
    _label(process_labels())


def link_resumed(previous_run: str | None) -> None:
    """Label the current flow run as the resumption of ``previous_run``."""
    if previous_run:
        _label({RESUMES: str(previous_run)})


def process_gone(labels: dict[str, Any], host: str | None = None) -> bool | None:
    """True when the labelled process is gone, False when it runs, None when the labels
    name no process of this host (nothing to tell from here)."""
    if labels.get(HOST) != (host or socket.gethostname()):
        return None
    try:
        pid, started = int(labels[PID]), float(labels[STARTED])
    except (KeyError, TypeError, ValueError):
        return None
    try:
        return abs(psutil.Process(pid).create_time() - started) > START_TOLERANCE
    except psutil.NoSuchProcess:
        return True
    except psutil.AccessDenied:  # another user's live process
        return False


def crash_message(labels: dict[str, Any], by: str) -> str:
    now = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    return (
        f"the process of this run (pid {labels.get(PID)} on {labels.get(HOST)}) is gone: it was killed "
        f"(SIGKILL, out of memory) or its machine stopped. Marked Crashed by {by} at {now}; what it wrote "
        "is kept and the same command resumes it."
    )


def reconcile(by: str = "mpc-factory", limit: int = 200) -> list[dict[str, str]]:
    """Mark ``Crashed`` this project's ``Running`` flow runs whose process on this host is
    gone; the runs marked, as ``{"id", "name", "flow", "pid"}``."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        FlowFilter,
        FlowFilterName,
        FlowRunFilter,
        FlowRunFilterState,
        FlowRunFilterStateType,
    )
    from prefect.client.schemas.objects import StateType
    from prefect.states import Crashed

    marked = []
    with get_client(sync_client=True) as client:
        runs = client.read_flow_runs(
            flow_filter=FlowFilter(name=FlowFilterName(any_=list(PROJECT_FLOWS))),
            flow_run_filter=FlowRunFilter(
                state=FlowRunFilterState(type=FlowRunFilterStateType(any_=[StateType.RUNNING]))
            ),
            limit=limit,
        )
        flows = {}
        for run in runs:
            labels = dict(run.labels or {})
            if not process_gone(labels):
                continue
            client.set_flow_run_state(run.id, Crashed(message=crash_message(labels, by)), force=True)
            if run.flow_id not in flows:
                flows[run.flow_id] = client.read_flow(run.flow_id).name
            marked.append({"id": str(run.id), "name": run.name, "flow": flows[run.flow_id], "pid": labels.get(PID)})
    return marked


def reconcile_and_report(by: str, say: Callable[[str], Any], warn: Callable[[str], Any]) -> list[dict[str, str]]:
    """:func:`reconcile`, each run marked told with ``say``; a failure to check is told
    with ``warn`` and does not stop the command (nothing it runs depends on it)."""
    try:
        marked = reconcile(by=by)
    except Exception as error:  # noqa: BLE001 - reported, and the command goes on
        warn(f"could not check for runs that died: {type(error).__name__}: {' '.join(str(error).split())}")
        return []
    for run in marked:
        say(
            f"flow run {run['id']} ({run['flow']}/{run['name']}) was left Running by pid {run['pid']}, "
            "which is gone: marked Crashed"
        )
    return marked
