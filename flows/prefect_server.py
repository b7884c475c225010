"""A ``prefect server start`` process supervised by this one: the CLI's temporary server
(when no PREFECT_API_URL is set) and the test session's server are both this.

The server runs in its own session: a terminal's Ctrl-C goes to the whole foreground
process group, and a server that died with it could not record how the run ended (the
run then stayed ``Running`` while the client retried a dead server for minutes).  With
``dies_with_parent`` it also gets SIGTERM when this process dies, even by SIGKILL.

Its output goes to a file, not a pipe (a full pipe would block the server), and a start
that fails or outlasts its deadline raises :class:`ServerDidNotStart` naming the
deadline, the server's last log lines and what to do.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

from flows.environment import STARTUP_TIMEOUT_ENV, InvalidSetting

#: Where this interpreter's console scripts (prefect, mpc-factory, dask) live.
PROGRAMS = Path(sys.executable).parent

#: The accepted startup deadlines, seconds.
STARTUP_RANGE = (1.0, 3600.0)

#: Log lines quoted when the server did not start.
LOG_LINES = 12


class ServerDidNotStart(RuntimeError):
    """The temporary Prefect server exited or did not answer within its deadline."""


def free_port() -> int:
    """A free TCP port on the loopback interface."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def startup_deadline(value=None) -> float:
    """The startup deadline in seconds: ``value``, else Prefect's
    ``PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS`` setting as loaded (environment or
    profile; flows.environment defaults it before Prefect loads); checked against
    :data:`STARTUP_RANGE`."""
    if value is None:
        from prefect.settings import PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS

        value = PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS.value()
    low, high = STARTUP_RANGE
    try:
        seconds = float(value)
    except (TypeError, ValueError):
        seconds = float("nan")
    if not low <= seconds <= high:
        raise InvalidSetting(f"{STARTUP_TIMEOUT_ENV}: must be in [{low:g}, {high:g}] seconds, got {value!r}")
    return seconds


def _prefect_program() -> str:
    program = PROGRAMS / "prefect"
    return str(program) if program.exists() else (shutil.which("prefect") or "prefect")


def dies_with_this_process(argv: list[str]) -> list[str]:
    """``argv`` run so that it gets SIGTERM when this process dies, even by SIGKILL (no
    handler of ours runs then): a server in its own session would otherwise outlive a
    killed CLI. Linux's parent-death signal, set by a small Python launcher that then
    execs ``argv`` (a preexec_fn is unsafe once threads run); elsewhere, as is."""
    if not sys.platform.startswith("linux"):
        return argv
    launcher = (
        "import ctypes, os, signal, sys; "
        "ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM); "  # PR_SET_PDEATHSIG
        "os.getppid() == int(sys.argv[1]) or sys.exit(1); "  # the parent died before prctl
        "os.execvp(sys.argv[2], sys.argv[2:])"
    )
    return [sys.executable, "-c", launcher, str(os.getpid()), *argv]


def stop_process_group(process: subprocess.Popen, first: int = signal.SIGTERM, timeout: float = 10.0) -> None:
    """Send ``first`` to the process group of ``process`` (started with
    start_new_session); SIGKILL the group if it is still there after ``timeout`` s."""
    try:
        os.killpg(process.pid, first)
    except ProcessLookupError:
        pass
    try:
        process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        process.wait()


def _last_lines(log, n: int = LOG_LINES) -> str:
    log.flush()
    log.seek(0)
    lines = [" ".join(line.split()) for line in log.read().decode(errors="replace").splitlines() if line.strip()]
    if not lines:
        return "(the server printed nothing yet)"
    return " | ".join(lines[-n:])


class TemporaryServer:
    """``prefect server start`` on a free loopback port, for as long as the ``with``
    block; ``api_url`` is its API once :meth:`start` returned.

    ``home``: its PREFECT_HOME (default: the environment's); ``services`` and ``ui``:
    Prefect's background services (schedules, cancellations) and the UI, off for a
    command's own server; ``log_path``: keep its output there (default: a temporary
    file); ``dies_with_parent``: SIGTERM it when this process dies; ``startup_timeout``:
    seconds it gets to answer (default: :func:`startup_deadline`).
    """

    def __init__(
        self,
        home: str | os.PathLike | None = None,
        *,
        services: bool = False,
        ui: bool = False,
        log_path: str | os.PathLike | None = None,
        dies_with_parent: bool = False,
        startup_timeout: float | None = None,
        env: dict[str, str] | None = None,
        stop_timeout: float = 10.0,
    ):
        self.port = free_port()
        self.api_url = f"http://127.0.0.1:{self.port}/api"
        self.health_url = f"{self.api_url}/health"
        self.timeout = startup_deadline(startup_timeout)
        self.startup_seconds: float | None = None
        self._home = home
        self._services, self._ui = services, ui
        self._log_path = log_path
        self._dies_with_parent = dies_with_parent
        self._env = env
        self._stop_timeout = stop_timeout
        self._process: subprocess.Popen | None = None
        self._log = None

    def _environment(self) -> dict[str, str]:
        env = {**os.environ, **(self._env or {})}
        env.pop("PREFECT_API_URL", None)  # the server must not report to another one
        if self._home is not None:
            env["PREFECT_HOME"] = str(self._home)
        if self._ui:
            env["PREFECT_UI_API_URL"] = self.api_url
        return env

    def start(self) -> str:
        """Start the server and wait until it answers; its API URL."""
        argv = [_prefect_program(), "server", "start", "--host", "127.0.0.1", "--port", str(self.port)]
        if not self._services:
            argv.append("--no-services")
        if not self._ui:
            argv.append("--no-ui")
        self._log = open(self._log_path, "w+b") if self._log_path else tempfile.TemporaryFile()
        started = time.monotonic()
        self._process = subprocess.Popen(
            dies_with_this_process(argv) if self._dies_with_parent else argv,
            env=self._environment(),
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            self._wait_until_healthy(started)
        except BaseException:
            self.stop()
            raise
        self.startup_seconds = time.monotonic() - started
        return self.api_url

    def _wait_until_healthy(self, started: float) -> None:
        deadline = started + self.timeout
        while True:
            try:
                with urllib.request.urlopen(self.health_url, timeout=2) as response:
                    if response.status == 200:
                        return
            except OSError:
                pass
            if self._process.poll() is not None:
                raise ServerDidNotStart(
                    f"the temporary Prefect server exited with code {self._process.returncode} before answering "
                    f"{self.health_url}; its last log lines: {_last_lines(self._log)}. Fix what they name, or "
                    "set PREFECT_API_URL to a running server (`prefect server start`)"
                )
            if time.monotonic() > deadline:
                raise ServerDidNotStart(
                    f"the temporary Prefect server did not answer {self.health_url} within {self.timeout:g} s "
                    f"({STARTUP_TIMEOUT_ENV}); its last log lines: {_last_lines(self._log)}. A first start on a "
                    "machine (new database, modules compiled) is the slowest: run the command again, raise "
                    f"{STARTUP_TIMEOUT_ENV} (e.g. 300), or start one server with `prefect server start` and set "
                    "PREFECT_API_URL=http://127.0.0.1:4200/api"
                )
            time.sleep(0.25)

    def running(self) -> bool:
        return self._process is not None and self._process.poll() is None

    def stop(self, timeout: float | None = None) -> None:
        """SIGTERM the server's process group, SIGKILL it after ``timeout`` s."""
        if self._process is not None and self._process.returncode is None:
            stop_process_group(self._process, signal.SIGTERM, self._stop_timeout if timeout is None else timeout)
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> TemporaryServer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


@contextlib.contextmanager
def reporting_to_prefect(command: str, say, warn) -> Iterator[None]:
    """Report the runs of ``command`` to PREFECT_API_URL, or to a temporary local server
    started for it (in its own session, stopped with this process).  Runs that an earlier
    command left Running when it died are reconciled first; ``say`` and ``warn`` print."""
    from prefect.settings import PREFECT_API_URL, PREFECT_HOME, temporary_settings

    from flows.runs import reconcile_and_report

    api_url = PREFECT_API_URL.value()
    if api_url:
        say(f"Prefect: reporting to {api_url}")
        reconcile_and_report(command, say, warn)
        yield
        return
    say(
        f"Prefect: no PREFECT_API_URL, running on a temporary local server (runs recorded under {PREFECT_HOME.value()})"
    )
    server = TemporaryServer(dies_with_parent=True)
    say(f"Starting temporary server on http://127.0.0.1:{server.port} (waiting up to {server.timeout:g} s)")
    server.start()
    say(f"temporary server answered in {server.startup_seconds:.1f} s")
    try:
        with temporary_settings(updates={PREFECT_API_URL: server.api_url}):
            reconcile_and_report(command, say, warn)
            yield
    finally:
        if server.running():
            drain_prefect_senders()
        server.stop()


def drain_prefect_senders() -> None:
    """This process's last logs and events go to the API while its server is still up: Prefect's
    senders would otherwise retry a stopped server at exit ("All connection attempts failed")."""
    try:
        from prefect.events.worker import EventsWorker
        from prefect.logging.handlers import APILogWorker

        APILogWorker.drain_all(timeout=10)
        EventsWorker.drain_all(timeout=10)
    except Exception:  # noqa: BLE001 - logs are best effort, the stop is not
        pass
