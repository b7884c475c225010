"""Solve time and success rate of the reactor over paper-distributed scenarios.

    python benchmarks/reactor_campaign.py --n-scenarios 50 --seed 0
    python benchmarks/reactor_campaign.py --smoke   # 3 scenarios, horizon 30: keeps this runnable

Prints the median / quantiles of the solve time, the success rate, how many needed
the fallback, and the compiled-vs-virtual-machine speed ratio on the first scenarios
(both solvers in this one process).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from optimal_control.ocp import FAILED, SOLVED_ON_FALLBACK, OcpSolver
from plants.model import get_model
from plants.sampling import draw_scenarios


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-scenarios", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--compare", type=int, default=5, help="scenarios for the compiled/VM ratio")
    parser.add_argument("--smoke", action="store_true", help="3 scenarios, horizon 30, one compared")
    args = parser.parse_args()
    horizon = None
    if args.smoke:
        args.n_scenarios, args.compare, horizon = 3, 1, 30

    reactor = get_model("parallel_reactor")
    draws = draw_scenarios(reactor, args.seed, range(args.n_scenarios))
    solver = OcpSolver(reactor, horizon=horizon)
    started = time.perf_counter()
    solver.solve(draws.x0[0], draws.w[0])  # builds and compiles (or loads) the NLP
    print(f"first solve incl. build/compile: {time.perf_counter() - started:.1f} s")
    solutions = [solver.solve(x0, w) for x0, w in zip(draws.x0, draws.w, strict=True)]
    times = np.array([s.solve_time for s in solutions])
    outcomes = [s.outcome for s in solutions]
    print(
        f"scenarios: {len(solutions)}  success: {np.mean([o != FAILED for o in outcomes]):.1%}  "
        f"fallback used: {outcomes.count(SOLVED_ON_FALLBACK)}  failed: {outcomes.count(FAILED)}"
    )
    print(
        f"solve time [s]: median {np.median(times):.3f}  p10 {np.quantile(times, 0.1):.3f}  "
        f"p90 {np.quantile(times, 0.9):.3f}  max {times.max():.3f}  total {times.sum():.1f}"
    )
    print(f"iterations: median {np.median([s.iterations for s in solutions]):.0f}")

    if args.compare:
        virtual = OcpSolver(reactor, horizon=horizon, compile=False)
        pairs = [
            (solver.solve(x0, w).solve_time, virtual.solve(x0, w).solve_time)
            for x0, w in zip(draws.x0[: args.compare], draws.w[: args.compare], strict=True)
        ]
        compiled_total, vm_total = map(sum, zip(*pairs, strict=True))
        print(
            f"compiled vs CasADi VM on {args.compare} scenarios: {compiled_total:.2f} s vs "
            f"{vm_total:.2f} s, ratio {vm_total / compiled_total:.2f}x"
        )


if __name__ == "__main__":
    main()
