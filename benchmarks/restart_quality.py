"""How close each MAP restart gets to the MAP: SciPy's trust-region least squares (``MapAnchor``,
the Python runtime's) against the C library's Levenberg-Marquardt (``BoundedRestartFilter``'s own
CasADi functions), on the same problems and at given evaluation counts.

The outputs and inputs are those of closed loops of the Python runtime (the SciPy MAP restarts,
a forest fitted on the training store) on the first scenarios of a cloud.  At each anchor step
each solver starts from its own last solution (the prior at the first anchor), as on line, and
its MAP cost (weighted output residuals and prior, the sum of squares) is divided by the least
cost any solver found there, that of 60 more evaluations from SciPy's solution included.  Per
anchor: the share of scenarios within 1 % of it, the median and the worst ratio.

    python benchmarks/restart_quality.py --train T --ideal I [--scenarios 30]
        [--scipy 8,15,30] [--bounded 8,15,30,12/8]
    python benchmarks/restart_quality.py --smoke   # tiny van der Pol stores made here (horizon 20)
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from closed_loop.bounded_restart import BoundedRestart, BoundedRestartFilter
from closed_loop.controllers import PolicyFeedback, simulate_controllers
from closed_loop.estimation import ExtendedKalmanFilter, MapAnchor
from learning.learners import DEPLOYABLE_KALMAN, PolicyDesign
from plants.model import get_model


class Bounded:
    """The bounded restart's solve alone: the filter's functions on frozen outputs."""

    def __init__(self, model, kalman, evaluations: int | tuple[int, ...], horizon: int):
        restart = BoundedRestart(evaluations=evaluations, budget=10_000)
        self.filter = BoundedRestartFilter(model, kalman, restart, horizon=horizon)

    def solve(self, y: np.ndarray, u: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, float]:
        f, anchor = self.filter, y.shape[0] - 1
        f.reset()
        f.outputs[: anchor + 1], f.inputs[:anchor], f.before[1 : anchor + 1] = y, u, u
        f.guess = guess.copy()
        f._begin(anchor)
        while not f._evaluations_done():
            f._evaluate()
        return f.best[0].reshape(-1).copy(), float(f.best[1].item())


class Scipy:
    """``MapAnchor.solve``'s least squares, returning its solution and cost (sum of squares)."""

    def __init__(self, anchor: MapAnchor, evaluations: int):
        self.anchor, self.evaluations = anchor, evaluations

    def solve(self, y: np.ndarray, u: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, float]:
        return scipy_solve(self.anchor, y, u, guess, self.evaluations)


def map_cost(anchor: MapAnchor, y: np.ndarray, u: np.ndarray, z0: np.ndarray) -> float:
    """MapAnchor's objective at z0 as a sum of squares (its ``cost`` is half of it)."""
    return 2 * anchor.cost(z0, y, u)


def scipy_solve(anchor: MapAnchor, y, u, guess, evaluations: int) -> tuple[np.ndarray, float]:
    """MapAnchor.solve's least squares in ``evaluations`` evaluations: its solution and cost (sum of squares)."""
    z0, result = anchor.fit(y, u, guess, evaluations)
    return z0, 2 * float(result.cost)


def loops(train_url: str, ideal_url: str, count: int):
    from storage.store import TrajectoryStore, load_here
    from tasks.evaluation import fit_policy_on_store

    train = load_here(TrajectoryStore(train_url).dataset())
    design = PolicyDesign(kalman=DEPLOYABLE_KALMAN, trees=10, leaves=1000)
    controller, _ = fit_policy_on_store(train, design, 0)
    ideal = load_here(TrajectoryStore(ideal_url).dataset()).isel(scenario=slice(0, count))
    model, horizon = get_model(ideal.attrs["model"]), ideal.sizes["time"] - 1
    runs = simulate_controllers(
        model,
        [PolicyFeedback("trf", controller, controller.feature_map)],
        ideal["x0"].values,
        ideal["w"].values,
        horizon=horizon,
    )
    return model, horizon, runs["trf"].y, runs["trf"].u


def ratios(model, horizon, y, u, solvers: dict) -> dict[str, np.ndarray]:
    """Each solver's cost over the least found, (scenarios, anchors)."""
    kalman = DEPLOYABLE_KALMAN
    anchor = MapAnchor(ExtendedKalmanFilter(model, kalman))
    steps = [a for a in kalman.anchor_steps if a < horizon]
    out = {name: np.zeros((y.shape[0], len(steps))) for name in solvers}
    polisher = Bounded(model, kalman, 60, horizon)
    for j in range(y.shape[0]):
        guesses = {name: anchor.kalman.z_prior.copy() for name in solvers}
        for index, a in enumerate(steps):
            ya, ua = y[j, : a + 1], u[j, :a]
            costs = {}
            for name, solver in solvers.items():
                guesses[name], costs[name] = solver.solve(ya, ua, guesses[name])
            start = guesses[next(n for n in solvers if n.startswith("SciPy"))]
            polished = polisher.solve(ya, ua, start)[1]
            least = min(min(costs.values()), polished, map_cost(anchor, ya, ua, start))
            for name in solvers:
                out[name][j, index] = costs[name] / least
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train")
    parser.add_argument("--ideal")
    parser.add_argument("--scenarios", type=int, default=30)
    parser.add_argument("--scipy", default="30,8,15")
    parser.add_argument("--bounded", default="8,15,30")
    parser.add_argument("--smoke", action="store_true", help="tiny van der Pol stores made here, 3 scenarios")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        if args.smoke:
            from benchmarks.sweep_cell import make_smoke_stores

            stores = make_smoke_stores(Path(scratch))
            args.train, args.ideal, args.scenarios, args.scipy, args.bounded = (
                stores["train"],
                stores["ideal"],
                3,
                "30,8",
                "8",
            )
        elif None in (args.train, args.ideal):
            parser.error("--train and --ideal are needed unless --smoke")
        compare(args)


def compare(args: argparse.Namespace) -> None:
    model, horizon, y, u = loops(args.train, args.ideal, args.scenarios)
    kalman = DEPLOYABLE_KALMAN
    anchor = MapAnchor(ExtendedKalmanFilter(model, kalman))
    solvers: dict = {f"SciPy trf, {n} evaluations": Scipy(anchor, int(n)) for n in args.scipy.split(",")}
    for n in args.bounded.split(","):  # a/b/...: one count per restart, the last repeated
        counts = tuple(int(v) for v in n.split("/"))
        solvers[f"bounded LM, {n} evaluations"] = Bounded(model, kalman, counts, horizon)
    steps = [a for a in kalman.anchor_steps if a < horizon]
    print(f"{y.shape[0]} scenarios; per anchor {steps}: share within 1 % of the least cost / median / worst ratio")
    for name, r in ratios(model, horizon, y, u, solvers).items():
        cells = [f"{(c <= 1.01).mean():.2f} / {np.median(c):.3g} / {c.max():.3g}" for c in r.T]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
