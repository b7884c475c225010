import json
import subprocess
import sys

import pytest


@pytest.mark.slow  # two fresh processes' imports and ten chunk writes: ~20 s under load
def test_store_layout_benchmark_smoke():
    done = subprocess.run(
        [sys.executable, "benchmarks/store_layout.py", "--smoke"], capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(next(line for line in done.stdout.splitlines() if line.startswith("{")))
    assert result["counts"]["pending"] == 100 and result["full_counts"] == {
        "pending": 0,
        "solved": 100,
        "solved_on_fallback": 0,
        "failed": 0,
    }
    assert result["full_pending_chunks"] == 0 and result["files"] < result["full_files"]
