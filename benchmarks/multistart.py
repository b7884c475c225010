"""What a deterministic multi-start buys: J* and solve time per set of initial guesses.

    python benchmarks/multistart.py --n-scenarios 200 --seed 0

Solves every scenario from each initial guess of ``optimal_control.ocp.INITIAL_GUESSES`` once
(the factory's primary solver, fatrop), then reads off every subset of guesses as the
multi-start the campaign config would run (best cost wins, ties to the earlier
guess): how often and by how much it lowers J* against the single default start, and
what it costs in solve time.  The last line is the chosen subset's improvement per
extra second.
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from optimal_control.ocp import INITIAL_GUESSES, OcpSolver
from plants.model import get_model
from plants.sampling import draw_scenarios


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-scenarios", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=None)
    parser.add_argument("--smoke", action="store_true", help="3 scenarios, horizon 40")
    args = parser.parse_args()
    if args.smoke:
        args.n_scenarios, args.horizon = 3, 40

    model = get_model("parallel_reactor")
    names = list(INITIAL_GUESSES)
    solvers = {g: OcpSolver(model, horizon=args.horizon, initial_guesses=(g,)) for g in names}
    draws = draw_scenarios(model, args.seed, range(args.n_scenarios))
    cost = np.full((args.n_scenarios, len(names)), np.nan)
    seconds = np.zeros((args.n_scenarios, len(names)))
    for i, (x0, w) in enumerate(zip(draws.x0, draws.w, strict=True)):
        for j, g in enumerate(names):
            s = solvers[g].solve(x0, w)
            seconds[i, j] = s.solve_time
            if s.outcome == "solved":
                cost[i, j] = s.cost
        print(
            f"scenario {i:3d}  "
            + "  ".join(f"{g} {cost[i, j]:9.4f} ({seconds[i, j]:.2f} s)" for j, g in enumerate(names)),
            flush=True,
        )

    single = cost[:, 0]
    print(f"\nsingle start {names[0]!r}: failed {np.isnan(single).sum()}, total solve time {seconds[:, 0].sum():.1f} s")
    best_gain_per_second, chosen = -np.inf, names[:1]
    for size in range(1, len(names) + 1):
        for subset in itertools.combinations(range(len(names)), size):
            if 0 not in subset:
                continue  # every multi-start keeps the default start first
            best = np.nanmin(cost[:, subset], axis=1)
            improved = (single - best) > 1e-6 * np.abs(best)
            relative = np.where(improved, (single - best) / np.abs(best), 0.0)
            extra_time = (seconds[:, subset].sum() - seconds[:, 0].sum()) / len(best)
            mean_gain = float(np.nanmean(single - best))
            label = "+".join(names[k] for k in subset)
            print(
                f"{label:40s} improves {improved.sum():3d}/{len(best)} scenarios, by "
                f"{np.nanmean(relative[improved]) if improved.any() else 0:.2%} on average "
                f"(max {np.nanmax(relative):.2%}); mean J* {np.nanmean(best):.4f}; "
                f"time x{seconds[:, subset].sum() / seconds[:, 0].sum():.2f}"
            )
            if size > 1 and extra_time > 0 and mean_gain / extra_time > best_gain_per_second:
                best_gain_per_second, chosen = mean_gain / extra_time, label
    print(
        f"best cost per second: {chosen} lowers mean J* by {best_gain_per_second:.4f} per extra "
        f"second of solve time per scenario"
    )


if __name__ == "__main__":
    main()
