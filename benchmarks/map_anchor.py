"""The deployable filter's MAP restart: its residuals and exact Jacobian from one compiled
rollout (closed_loop.estimation.MapAnchor.trajectory, the candidate) against the same
quantities walked step by step in Python through the EKF's two compiled step functions
(the baseline, the first implementation), on the reactor's stored optimal trajectories;
prints both times per evaluation, the ratio, and the largest difference between the two.

    python benchmarks/map_anchor.py [--k 20,40,80,160] [--repeats 50]
    python benchmarks/map_anchor.py --smoke   # k = 3, 5, two repeats: keeps this runnable
"""

from __future__ import annotations

import argparse
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from closed_loop.estimation import MapAnchor, kalman_filter
from learning.learners import DEPLOYABLE_KALMAN
from plants.discretization import BatchPlant
from plants.model import get_model
from plants.sampling import draw_scenarios


def stepwise_trajectory(anchor: MapAnchor, z0: np.ndarray, y: np.ndarray, u: np.ndarray):
    """The baseline: the same residuals, Jacobian, z_k and dz_k/dz_0, one step at a time."""
    kalman, n_z = anchor.kalman, z0.size
    predict, measure = kalman._functions(1)
    sigma = kalman.settings.anchor_sigma_y
    z, sensitivity = z0.copy(), np.eye(n_z)
    residuals, jacobian = np.empty(y.shape), np.empty((*y.shape, n_z))
    before = kalman.u_before
    for i in range(y.shape[0]):
        predicted, d_output = measure(z[None], before[None])
        residuals[i] = (y[i] - predicted[0]) / sigma
        jacobian[i] = -(d_output.reshape(n_z, -1).T @ sensitivity) / sigma
        if i < u.shape[0]:
            z_next, d_state = predict(z[None], u[i][None])
            sensitivity = d_state.reshape(n_z, n_z).T @ sensitivity
            z, before = z_next[0].copy(), u[i]
    return residuals, jacobian, z, sensitivity


def _seconds(function, repeats: int) -> float:
    started = time.perf_counter()
    for _ in range(repeats):
        function()
    return (time.perf_counter() - started) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--k", default="20,40,80,160", help="restart steps to time")
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--smoke", action="store_true", help="k = 3, 5 and two repeats")
    args = parser.parse_args()
    if args.smoke:
        args.k, args.repeats = "3,5", 2
    model = get_model("parallel_reactor")
    draws = draw_scenarios(model, 11, range(1))
    u = np.random.default_rng(0).uniform(model.input_lower[0], model.input_upper[0], (1, model.horizon, 1))
    _, y, _ = BatchPlant(model).simulate(draws.x0, u, draws.w)
    kalman = kalman_filter(model, DEPLOYABLE_KALMAN)
    kalman.start(1)
    anchor = MapAnchor(kalman)
    z0 = kalman.z_prior.copy()
    print("| k | compiled rollout | step by step | ratio | largest difference |")
    print("|---|---|---|---|---|")
    largest = 0.0
    for k in (int(v) for v in args.k.split(",")):
        outputs, inputs = y[0, : k + 1], u[0, :k]
        if k + 1 not in kalman._rollouts:
            kalman.sensitivity_rollout(k + 1)
        candidate = _seconds(partial(anchor.trajectory, z0, outputs, inputs), args.repeats)
        baseline = _seconds(partial(stepwise_trajectory, anchor, z0, outputs, inputs), args.repeats)
        difference = max(
            float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))
            for a, b in zip(
                anchor.trajectory(z0, outputs, inputs), stepwise_trajectory(anchor, z0, outputs, inputs), strict=True
            )
        )
        largest = max(largest, difference)
        print(
            f"| {k} | {1e3 * candidate:.3f} ms | {1e3 * baseline:.3f} ms | {baseline / candidate:.1f}x "
            f"| {difference:.1e} (relative) |"
        )
    print(f"largest relative difference, compiled rollout against step by step: {largest:.1e}")


if __name__ == "__main__":
    main()
