"""``benchmarks/scale.py --smoke`` (issue 24's cost curves) keeps running: the generate flow
and the former dispatch on the one-state plant, a synthetic fill, check, derivation and fit,
the table and the figure."""

import os
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_scale_benchmark_smoke(prefect_server, tmp_path):
    figure = tmp_path / "scale.png"
    result = subprocess.run(
        [sys.executable, "benchmarks/scale.py", "--smoke", "--figure", str(figure)],
        env={**os.environ, "PREFECT_API_URL": prefect_server},
        capture_output=True,
        text=True,
        timeout=600,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    lines = result.stdout.strip().splitlines()
    header = next(index for index, line in enumerate(lines) if line.split()[:2] == ["n", "create"])
    rows = [line.split() for line in lines[header + 1 : header + 3]]
    assert [row[0] for row in rows] == ["40", "200"]  # solved, then synthetically filled
    assert rows[0][6] != "-" and rows[0][7] != "-" and rows[1][6] == "-"  # overhead: candidate and former
    assert lines[-2].startswith("overhead per scenario while chunks ran")
    assert figure.stat().st_size > 0
