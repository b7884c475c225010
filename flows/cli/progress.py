"""Live progress of a command's long stages: rich's bar on a terminal (done / failed /
rate / ETA), one plain line at a bounded rate when stdout is a pipe or a file (a log
must not get a line per chunk, nor wait until the end for its first)."""

from __future__ import annotations

import time
from contextlib import contextmanager

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

from flows.cli.session import console, say

#: Seconds between two plain progress lines of one stage (stdout not a terminal).
PLAIN_LINE_EVERY_S = 10.0


class RateColumn(ProgressColumn):
    """Chunks per second, once rich has measured it."""

    def render(self, task) -> Text:
        return Text("–/s" if task.speed is None else f"{task.speed:.2f}/s")


class StageProgress:
    """The chunks of each stage: ``planned`` opens a stage, ``chunk`` counts one done or
    failed (flows.generate's events), ``stage`` names a stage without chunks."""

    def __init__(self, progress: Progress | None) -> None:
        self.progress = progress
        self.bar = None
        self.name, self.total, self.done, self.failed, self.unit = "", 0, 0, 0, "chunks"
        self.started = self.last_line = time.monotonic()

    def __call__(self, event: str, payload: dict) -> None:
        if event == "planned":
            self._open(payload["store"].rstrip("/").rsplit("/", 1)[-1], len(payload["pending"]), "chunks")
        elif event == "stage":
            self._open(payload["name"], payload.get("total"), payload.get("unit", "chunks"))
        elif event == "chunk":
            self.done += 1
            self.failed += not payload.get("ok", True)
            self._show(final=self.done == self.total)

    def _open(self, name: str, total: int | None, unit: str) -> None:
        self.name, self.total, self.done, self.failed, self.unit = name, total or 0, 0, 0, unit
        self.started = self.last_line = time.monotonic()
        if self.progress is None:
            say(f"{name}: started" + (f", {total} {unit}" if total else ""))
            return
        if self.bar is not None:
            self.progress.stop_task(self.bar)
        self.bar = self.progress.add_task(name, total=total, failed=0)

    def _show(self, final: bool) -> None:
        if self.progress is not None and self.bar is not None:
            self.progress.update(self.bar, advance=1, failed=self.failed)
            return
        now = time.monotonic()
        if final or now - self.last_line >= PLAIN_LINE_EVERY_S:
            self.last_line = now
            say(plain_line(self.name, self.done, self.failed, self.total, now - self.started, self.unit))


def plain_line(name: str, done: int, failed: int, total: int, elapsed: float, unit: str = "chunks") -> str:
    """``name: 3/8 chunks (1 failed), 0.40/s, ETA 12 s`` (the ETA once the rate is known)."""
    rate = done / elapsed if elapsed > 0 else 0.0
    eta = f", ETA {(total - done) / rate:.0f} s" if rate > 0 and total > done else ""
    return f"{name}: {done}/{total} {unit} ({failed} failed), {rate:.2f}/s{eta}"


@contextmanager
def stage_progress():
    """A :class:`StageProgress` to pass to flows.generate.listening."""
    if not console.is_terminal:
        yield StageProgress(None)
        return
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("failed {task.fields[failed]}"),
        RateColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=console, transient=False) as progress:
        yield StageProgress(progress)


@contextmanager
def live_progress():
    """Every stage of the flows this process runs, shown as it goes (reproduce, certify,
    aggregate: their campaigns' chunks and their own stages' units)."""
    from flows.generate import listening  # Prefect: only once a flow runs

    with stage_progress() as on_event, listening(on_event):
        yield
