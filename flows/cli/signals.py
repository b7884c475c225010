"""Ctrl-C and SIGTERM stop a run within seconds, whatever stdout and stderr are."""

from __future__ import annotations

import contextlib
import os
from typing import NoReturn

import typer

from flows.cli.session import invocation, say_error


def silence_dead_pipes() -> None:
    """Point stdout and stderr at /dev/null as soon as they are pipes whose reader is gone
    (a Ctrl-C reaches ``| tee`` too; a reader killed on its own): every later write would
    fail, and a failing write (a log line, the progress bar, the last message) must not
    turn a stop into a crash.  Blocks until no pipe is left to watch: run it in a thread."""
    import select
    import stat

    poller = select.poll()
    watching = set()
    for fd in (1, 2):
        try:
            if stat.S_ISFIFO(os.fstat(fd).st_mode):
                poller.register(fd, 0)  # no events asked: poll wakes on POLLERR / POLLHUP only
                watching.add(fd)
        except OSError:
            pass
    while watching:
        for fd, _ in poller.poll():
            if fd in watching:
                poller.unregister(fd)
                watching.discard(fd)
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, fd)
                os.close(devnull)


@contextlib.contextmanager
def stop_on_signals():
    """The run unwinds on Ctrl-C or SIGTERM (the flow run is marked Crashed, the cluster
    and the lease are closed) instead of vanishing with its run left Running.  A pipe
    whose reader died (with the same Ctrl-C, or killed) is silenced the moment it breaks;
    a second signal during the unwinding gives the leases back and exits at once."""
    import signal
    import threading

    threading.Thread(target=silence_dead_pipes, name="dead-pipe watch", daemon=True).start()
    this = invocation()

    def interrupt(signum, frame):
        if this.stopped_by is not None:  # the second Ctrl-C: stop now, lease released
            from storage.lease import release_all

            release_all()
            os._exit(128 + signum)
        this.stopped_by = signum
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    previous = {number: signal.signal(number, interrupt) for number in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def interrupted(what: str, resume: str) -> NoReturn:
    """End an interrupted command: what is kept, how to resume, and the shell's exit code
    for the signal (130 for Ctrl-C, 143 for SIGTERM)."""
    say_error(
        f"{what} interrupted: what was written is kept (in-flight chunks stay pending), "
        f"the Prefect run is marked Crashed; {resume}",
        style="yellow",
    )
    raise typer.Exit(128 + (invocation().stopped_by or 2))


@contextlib.contextmanager
def resumable(what: str, resume):
    """Run a long command: signals stop it cleanly, and an interruption ends it with
    :func:`interrupted` (``resume()`` says how to go on; raised as is with ``--debug``)."""
    try:
        with stop_on_signals():
            yield
    except KeyboardInterrupt:
        if invocation().debug:
            raise
        interrupted(what, resume())
