"""Seconds from ``prefect server start`` to its first healthy answer: the temporary server
every flow command starts when no PREFECT_API_URL is set (flows.prefect_server).

- cold: a fresh PREFECT_HOME (the database is created and migrated) and
  PYTHONDONTWRITEBYTECODE=1 (every module compiled from source, as on a machine that
  sets it, or the first start after an install);
- warm, no bytecode: the same PREFECT_HOME again (database there), still compiling;
- warm: the same PREFECT_HOME and a bytecode cache (PYTHONPYCACHEPREFIX) filled by the
  start before.

    python benchmarks/server_start.py --repeats 3
    python benchmarks/server_start.py --smoke   # one repeat: keeps this runnable
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from flows.prefect_server import TemporaryServer


def start_seconds(home: Path, env: dict[str, str]) -> float:
    with TemporaryServer(home, startup_timeout=600, env=env) as server:
        return server.startup_seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--smoke", action="store_true", help="one repeat")
    args = parser.parse_args()
    if args.smoke:
        args.repeats = 1
    rows: dict[str, list[float]] = {"cold": [], "warm, no bytecode": [], "warm": []}
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory() as work:
            home, cache = Path(work) / "home", Path(work) / "pycache"
            no_bytecode = {"PYTHONDONTWRITEBYTECODE": "1"}
            rows["cold"].append(start_seconds(home, no_bytecode))
            rows["warm, no bytecode"].append(start_seconds(home, no_bytecode))
            with_bytecode = {"PYTHONDONTWRITEBYTECODE": "", "PYTHONPYCACHEPREFIX": str(cache)}
            start_seconds(home, with_bytecode)  # fills the cache
            rows["warm"].append(start_seconds(home, with_bytecode))
    for name, values in rows.items():
        print(
            f"{name:>18}: median {statistics.median(values):5.1f} s, max {max(values):5.1f} s "
            f"({', '.join(f'{v:.1f}' for v in values)})"
        )


if __name__ == "__main__":
    main()
