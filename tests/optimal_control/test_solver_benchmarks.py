"""Every benchmark under benchmarks/ but those run beside their room's tests (chunk_overhead,
orchestration: tests/flows/test_generate.py; sweep_cell: tests/tasks/test_sweeping.py)
runs here in its --smoke mode (tiny sizes) so it cannot rot; timings are never asserted."""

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
        ("reactor_campaign.py", "compiled vs CasADi VM on 1 scenarios:", ["scenarios: 3  success: 100.0%"]),
        ("map_anchor.py", "largest relative difference, compiled rollout against step by step:", ["| 5 |"]),
        ("deployable.py", "CE output NMPC mean step time / deployable's (same run):", ["OutputFeedback.step of"]),
        ("server_start.py", "warm: median", ["cold: median", "warm, no bytecode: median"]),
        ("restart_quality.py", "| bounded LM, 8 evaluations |", ["3 scenarios; per anchor [15]"]),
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
    lines = [line.strip() for line in run.stdout.strip().splitlines()]
    assert lines[-1].startswith(last_words), lines[-3:]
    for text in also_printed:
        assert text in run.stdout


def test_every_benchmark_has_a_smoke_mode_that_a_test_runs():
    """A new benchmark without --smoke, or whose smoke run no test starts, fails here."""
    sources = "\n".join(path.read_text() for path in (ROOT / "tests").rglob("test_*.py"))
    for script in sorted((ROOT / "benchmarks").glob("*.py")):
        assert '"--smoke"' in script.read_text(), f"{script.name}: no --smoke mode"
        assert script.name in sources, f"{script.name}: no test runs its --smoke mode"
