"""Progress of the long stages when stdout is not a terminal: one line when a stage
starts, then at most one every PLAIN_LINE_EVERY_S, and the last one at the end."""

from __future__ import annotations

from flows.cli import progress
from flows.cli.progress import StageProgress, plain_line


def test_plain_line_says_done_failed_rate_and_eta():
    assert plain_line("train.zarr", 3, 1, 8, 10.0) == "train.zarr: 3/8 chunks (1 failed), 0.30/s, ETA 17 s"
    assert plain_line("train.zarr", 8, 0, 8, 4.0) == "train.zarr: 8/8 chunks (0 failed), 2.00/s"


def test_plain_progress_prints_at_a_bounded_rate(capsys, monkeypatch):
    monkeypatch.setattr(progress, "PLAIN_LINE_EVERY_S", 3600.0)
    stages = StageProgress(None)
    stages("planned", {"pending": list(range(100)), "n_chunks": 100, "store": "memory://runs/train.zarr"})
    for chunk in range(100):
        stages("chunk", {"chunk": chunk, "ok": chunk != 7})
    stages("stage", {"name": "deployable controller", "total": None})
    stages("stage", {"name": "sweep cells", "total": 2, "unit": "cells"})
    stages("chunk", {"ok": True})
    stages("chunk", {"ok": True})
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "train.zarr: started, 100 chunks"
    assert lines[1].startswith("train.zarr: 100/100 chunks (1 failed)")
    assert lines[2:4] == ["deployable controller: started", "sweep cells: started, 2 cells"]
    assert lines[4].startswith("sweep cells: 2/2 cells (0 failed)")
    assert len(lines) == 5


def test_chunk_counts_name_the_scenarios_right():
    from flows.config import describe_chunks

    assert describe_chunks(12, 8) == "2 chunks (8 scenarios each, the last 4)"
    assert describe_chunks(16, 8) == "2 chunks (8 scenarios each)"
    assert describe_chunks(3, 8) == "1 chunk of 3 scenarios"
