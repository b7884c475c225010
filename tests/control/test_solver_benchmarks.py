"""The solver benchmarks run (tiny sizes) so they cannot rot; timings are never asserted."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("script, last_words", [
    ("solve_speed.py", "median solve-time ratio (baseline / candidate):"),
    ("multistart.py", "best cost per second:"),
    ("dompc_compare.py", "total-time ratio (do-mpc / factory):"),
])
def test_benchmark_smoke(script, last_words):
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--smoke"],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    lines = run.stdout.strip().splitlines()
    assert lines[-1].startswith(last_words), lines[-3:]
    if script == "solve_speed.py":
        assert "success 100.0%" in run.stdout  # four easy scenarios: both solvers converge
