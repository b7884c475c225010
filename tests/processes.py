"""What the fault tests (and scripts/fault_probe.py) read off a running command: the
processes it left, its store's progress, the environment of a temporary Prefect server."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import zarr


def _stat_fields(entry: Path) -> list[str] | None:
    """Fields of /proc/PID/stat after the command name, or None when the process is gone."""
    try:
        return (entry / "stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def _processes():
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            yield entry


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (children, their children, ...)."""
    parents: dict[int, list[int]] = {}
    for entry in _processes():
        fields = _stat_fields(entry)
        if fields is not None and fields[0] != "Z":
            parents.setdefault(int(fields[1]), []).append(int(entry.name))
    found, todo = set(), [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def alive(pids) -> list[int]:
    """The pids that still run (not zombies)."""
    left = []
    for pid in pids:
        fields = _stat_fields(Path("/proc") / str(pid))
        if fields is not None and fields[0] != "Z":
            left.append(pid)
    return left


def alive_in_group(pgid: int) -> list[int]:
    """Live (not zombie) processes of a process group."""
    return [
        int(entry.name)
        for entry in _processes()
        if (fields := _stat_fields(entry)) is not None and fields[0] != "Z" and int(fields[2]) == pgid
    ]


def servers_on(port: str) -> list[int]:
    """Live processes whose command line is ``prefect server start ... --port PORT``."""
    found = []
    for entry in _processes():
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        fields = _stat_fields(entry)
        if fields is not None and fields[0] != "Z" and b"server" in argv and b"start" in argv and port.encode() in argv:
            found.append(int(entry.name))
    return found


def store_status(store) -> np.ndarray | None:
    """The store's status array, or None while it does not exist or its template is being written."""
    try:
        return np.asarray(zarr.open_group(str(store), mode="r")["status"][:])
    except Exception:  # not created yet, or its template is being written
        return None


def written(store) -> int:
    """Scenarios written (not pending); 0 before the store exists."""
    status = store_status(store)
    return 0 if status is None else int(np.sum(status != 0))


def temporary_server_environment(home, template=None) -> dict:
    """This environment without PREFECT_API_URL (the command starts its temporary server),
    with its own PREFECT_HOME; ``template``: a PREFECT_HOME copied there first (the
    ``migrated_prefect_home`` fixture's: database created and migrated, no runs)."""
    if template is not None:
        shutil.copytree(template, home)
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update(PREFECT_HOME=str(home), PREFECT_SERVER_ANALYTICS_ENABLED="false", COLUMNS="300")
    return env
