"""A relabel (the OCP over the whole horizon with the first k inputs fixed, one compiled
NLP) against a direct shrinking-horizon solve (the stage-weighted NLP from the state
the fixed inputs reach, horizon N - k), on the same (scenario, k), interleaved.  The
prefix is a bang-bang law no optimum would apply, so the state is off-optimal.

    .venv/bin/python benchmarks/relabel.py [--scenarios 20] [--smoke]

Prints per k how often the tails' costs agree (to 1e-6 relative), how often the relabel's
is better or worse and by how much; last line: median solve-time ratio (relabel / direct).
"""

from __future__ import annotations

import argparse

import numpy as np

from optimal_control.ocp import OcpSolver
from plants.model import get_model
from plants.sampling import draw_scenarios


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--scenarios", type=int, default=20)
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args()
    model = get_model("parallel_reactor")
    horizon = 30 if args.smoke else model.horizon
    switches = [10, 20] if args.smoke else [25, 75, 125, 175, 225]
    n = 2 if args.smoke else args.scenarios
    compile = not args.smoke  # the smoke run checks the code, not gcc
    relabel = OcpSolver(model, horizon=horizon, compile=compile)
    direct = OcpSolver(model, horizon=horizon, stage_weighted=True, compile=compile)
    relabel.prepare(), direct.prepare()
    draws = draw_scenarios(model, args.seed, range(n))
    lower, upper = model.input_lower[0], model.input_upper[0]
    ratios = []
    for k in switches:
        prefix = np.where(np.arange(k)[:, None] % 30 < 15, upper, lower + 0.2 * (upper - lower))
        agree, better, worse, relative, times = 0, 0, 0, [], []
        for x0, w in zip(draws.x0, draws.w, strict=True):
            fixed = relabel.solve(x0, w, fixed_inputs=prefix)
            state = fixed.x[k]
            shrunk = direct.solve(state, w, remaining=horizon - k)
            if not (fixed.succeeded and shrunk.succeeded):
                continue
            _, _, prefix_cost = relabel.plant.simulate(x0[None], prefix[None], w[None])
            gap = (fixed.cost - prefix_cost[0] - shrunk.cost) / abs(shrunk.cost)
            agree += abs(gap) <= 1e-6
            better += gap < -1e-6
            worse += gap > 1e-6
            relative.append(gap)
            times.append(fixed.solve_time / shrunk.solve_time)
        ratios.extend(times)
        relative = np.array(relative)
        print(
            f"k = {k:3d}: {len(relative)} pairs, agree {agree}, relabel better {better} "
            f"(by up to {100 * max(0.0, -relative.min(initial=0.0)):.3g} %), worse {worse} "
            f"(by up to {100 * max(0.0, relative.max(initial=0.0)):.3g} %); "
            f"median time ratio {np.median(times):.2f}"
        )
    print(f"median solve-time ratio (relabel / direct): {np.median(ratios):.2f} over {len(ratios)} pairs")


if __name__ == "__main__":
    main()
