"""The solver and baseline benchmarks run (tiny sizes) so they cannot rot; timings are
never asserted."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    "script, last_words, also_printed",
    [
        (
            "solve_speed.py",
            "median solve-time ratio (baseline / candidate):",
            # four easy scenarios: both solvers converge
            ["success 100.0%"],
        ),
        ("multistart.py", "best cost per second:", []),
        ("dompc_compare.py", "total-time ratio (do-mpc / factory):", []),
        ("shrinking_horizon.py", "median solve-time ratio (per-horizon / weighted):", []),
        ("relabel.py", "median solve-time ratio (relabel / direct):", ["agree"]),
        (
            "baselines.py",
            "on-line cost ratio (CE output NMPC / threshold rule)",
            ["ideal replay reproduces J* to 0.0e+00", "failed_solves = 0"],
        ),
    ],
)
def test_benchmark_smoke(script, last_words, also_printed):
    run = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), "--smoke"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    lines = run.stdout.strip().splitlines()
    assert lines[-1].startswith(last_words), lines[-3:]
    for text in also_printed:
        assert text in run.stdout
