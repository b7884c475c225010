"""Why the deployable controller's worst loops fail: at each MAP restart of its filter, the
MAP objective at the restart's estimate against the objective at the truth, and the
errors of x and w before and after the restart.

    python scripts/tail_diagnosis.py --stores DIR --controller CONTROLLER_DIR --scenarios 221,157,88

The closed loop of the controller (its filter's settings, its policy) runs on the given
scenarios of DIR/<cloud>_ideal.zarr; its filter is then replayed on the loop's own outputs and
inputs (the filter is deterministic, so it is the same filter), and at each anchor step k it
prints, per scenario: the objective J(z_0) (half the squared weighted residuals) at the
restart's estimate, at the truth, and at the solves started from the truth and from the prior;
the relative error of w of the estimate; and the filter's x_k error (relative to the X0 box)
and w error just before and just after the restart.  ``truth < estimate`` says the solver
stopped short of the MAP (a local minimum or too few evaluations): multi-start or more
evaluations help; ``estimate <= truth`` says the outputs do not pin w down (only the prior
and the policy's robustness help).
"""

import argparse

import numpy as np

from closed_loop.controllers import PolicyFeedback, simulate_controllers
from closed_loop.estimation import parameters_from
from closed_loop.features import FeatureMap
from closed_loop.metrics import relative_gaps
from learning.export import load_controller
from plants.model import get_model
from storage.store import TrajectoryStore

parser = argparse.ArgumentParser()
parser.add_argument("--stores", required=True)
parser.add_argument("--cloud", default="sel")
parser.add_argument("--controller", required=True)
parser.add_argument("--scenarios", required=True, help="comma-separated scenario ids")
args = parser.parse_args()

ids = [int(s) for s in args.scenarios.split(",")]
ideal = TrajectoryStore(f"{args.stores}/{args.cloud}_ideal.zarr").load().sel(scenario=ids)
controller = load_controller(args.controller)
feature_map = controller.feature_map
model = get_model(controller.model_name)
horizon = ideal.sizes["time"] - 1
x0, w = ideal["x0"].values, ideal["w"].values
loops = simulate_controllers(
    model,
    [
        PolicyFeedback("deployable", controller, feature_map),
        PolicyFeedback("oracle", controller, FeatureMap("state+w+clock")),
    ],
    x0,
    w,
    horizon=horizon,
)
run = loops["deployable"]
gaps = relative_gaps(run.cost, ideal["cost"].values)
oracle = relative_gaps(loops["oracle"].cost, ideal["cost"].values)
x_true, y, u = run.x, run.y, run.u

online = PolicyFeedback("replay", controller, feature_map)
online.start(model, horizon, len(ids))
kalman = online.features.filter
assert kalman is not None and kalman.anchor is not None
anchor = kalman.anchor
w0 = kalman.w0
truth0 = np.concatenate([x0, np.log(w / w0)], axis=1)
width = np.asarray(model.x0_upper, dtype=float) - np.asarray(model.x0_lower, dtype=float)


def errors(z: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(B,) max |x_k error| / box width and (B, n_w) relative w errors of the filter's z."""
    x_error = np.max(np.abs(z[:, : model.n_x] - x_true[:, k]) / width, axis=1)
    w_hat = parameters_from(z[:, model.n_x :], w0, kalman.settings.parametrization)
    return x_error, w_hat / w - 1


def fmt(values) -> str:
    return "(" + ", ".join(f"{v:+.3f}" for v in values) + ")"


rows: dict[int, list[str]] = {j: [] for j in range(len(ids))}
for k in range(horizon + 1):
    if k > 0:
        kalman.predict(u[:, k - 1])
    kalman._correct(y[:, k])
    kalman.outputs.append(y[:, k].copy())
    if k not in kalman.settings.anchor_steps:
        continue
    ys, us = y[:, : k + 1], u[:, :k]
    before = errors(kalman.z, k)
    costs = []
    for j in range(len(ids)):
        guess = kalman.anchor_guesses[j]
        start = kalman.z_prior if guess is None else guess
        solved = anchor.solve(ys[j], us[j], start)
        from_truth = anchor.solve(ys[j], us[j], truth0[j])
        from_prior = anchor.solve(ys[j], us[j], kalman.z_prior)
        costs.append(
            [
                anchor.cost(z[0], ys[j], us[j]) if z is not None else np.nan
                for z in (solved, (truth0[j],), from_truth, from_prior)
            ]
            + [solved[0] if solved is not None else None]
        )
    anchor.restart(ys, us)
    after = errors(kalman.z, k)
    for j in range(len(ids)):
        estimate, truth, from_truth, from_prior, z0 = costs[j]
        w_map = parameters_from(z0[model.n_x :], w0, kalman.settings.parametrization) / w[j] - 1
        rows[j].append(
            f"  k={k:3d}  J(est) {estimate:10.2f}  J(truth) {truth:8.2f}  J(from truth) {from_truth:8.2f}  "
            f"J(from prior) {from_prior:10.2f}  | MAP w err {fmt(w_map)}  | before: x {before[0][j]:.3f} "
            f"w {fmt(before[1][j])}  after: x {after[0][j]:.3f} w {fmt(after[1][j])}"
        )
final = errors(kalman.z, horizon)
for j, scenario in enumerate(ids):
    print(
        f"scenario {scenario}: gap {100 * gaps[j]:.1f} % (oracle {100 * oracle[j]:.1f} %), "
        f"w/w0 - 1 {fmt(w[j] / w0 - 1)}; final x err {final[0][j]:.3f}, w err {fmt(final[1][j])}"
    )
    print("\n".join(rows[j]))
