"""Shrinking-horizon NMPC: one stage-weighted NLP for every remaining horizon R, or one
NLP per R?  Same scenarios, same states, interleaved: for each R the cost and solve
time of ``OcpSolver(stage_weighted=True).solve(..., remaining=R)`` beside
``OcpSolver(horizon=R).solve(...)`` (whose build + compile time is reported apart).

    .venv/bin/python benchmarks/shrinking_horizon.py [--smoke]

Last line: median solve-time ratio (per-horizon / weighted) and total time ratio
including builds, for a campaign re-solving every K steps.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from optimal_control.ocp import OcpSolver
from plants.model import get_model
from plants.sampling import draw_scenarios


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--scenarios", type=int, default=4)
    args = parser.parse_args()
    model = get_model("parallel_reactor")
    horizon = 30 if args.smoke else model.horizon
    remainings = [horizon, horizon // 2, max(horizon // 10, 2)] if args.smoke else [250, 200, 150, 100, 50, 25, 10]
    n = 2 if args.smoke else args.scenarios
    draws = draw_scenarios(model, 11, range(n))
    w0 = np.asarray(model.w_nominal, dtype=float)
    started = time.perf_counter()
    compile = not args.smoke  # the smoke run checks the code, not gcc
    weighted = OcpSolver(model, horizon=horizon, stage_weighted=True, compile=compile)
    weighted.prepare()
    weighted_build = time.perf_counter() - started
    print(f"weighted NLP (N={horizon}) build+compile {weighted_build:.1f} s")
    ratios, builds, weighted_total, per_total = [], [], 0.0, 0.0
    for R in remainings:
        started = time.perf_counter()
        single = OcpSolver(model, horizon=R, compile=compile)
        single.prepare()
        build = time.perf_counter() - started
        builds.append(build)
        gaps, t_w, t_s = [], [], []
        for i in range(n):
            a = weighted.solve(draws.x0[i], w0, remaining=R)
            b = single.solve(draws.x0[i], w0)
            t_w.append(a.solve_time)
            t_s.append(b.solve_time)
            gaps.append((a.cost - b.cost) / max(abs(b.cost), 1e-12))
            assert a.succeeded and b.succeeded, (a.messages, b.messages)
        weighted_total += sum(t_w)
        per_total += sum(t_s)
        ratios.append(np.median(t_s) / np.median(t_w))
        print(
            f"R={R:4d}: weighted {np.median(t_w) * 1e3:8.1f} ms  per-horizon {np.median(t_s) * 1e3:8.1f} ms "
            f"(build {build:5.1f} s)  (J_weighted - J_per)/|J_per| min {min(gaps):+.1e} max {max(gaps):+.1e}"
        )
    print(f"per-horizon builds: median {np.median(builds):.1f} s each (a K-step shrinking campaign needs N/K of them)")
    print(
        f"median solve-time ratio (per-horizon / weighted): {np.median(ratios):.2f}; "
        f"total with builds {(per_total + sum(builds)) / (weighted_total + weighted_build):.2f}"
    )


if __name__ == "__main__":
    main()
