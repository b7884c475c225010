"""What the outputs identify, and how well the filters estimate it, on a cloud's optimal
trajectories (issue 15's estimator study; docs/deployable.md quotes its output).

For each scenario of the cloud (a campaign store), along its stored optimal inputs:
the Cramer-Rao standard deviation of each unknown (x0, w / w0) from the outputs y_0..y_k
(closed_loop.estimation.identifiability, output noise sigma 1e-3, no prior) for a few k,
and each filter's error against time, the deployable controller's (MAP restarts) last.

    python scripts/estimation_study.py runs/stores/sel_ideal.zarr [--scenarios 30]
"""

import argparse
import time

import numpy as np

from closed_loop.estimation import KalmanSettings, identifiability, kalman_filter
from closed_loop.features import closed_loop_outputs
from learning.learners import DEPLOYABLE_KALMAN
from plants.model import get_model
from storage.store import TrajectoryStore

parser = argparse.ArgumentParser()
parser.add_argument("store")
parser.add_argument("--scenarios", type=int, default=30)
parser.add_argument("--times", default="10,25,50,100,250")
args = parser.parse_args()
ds = TrajectoryStore(args.store).load()
ds = ds.isel(scenario=np.flatnonzero(ds.status.values == 1))
model = get_model(ds.attrs["model"])
x, u, w = ds.x.values, ds.u.values[:, :-1], ds.w.values
times = [int(k) for k in args.times.split(",")]

print(f"Cramer-Rao std from y_0..y_k (sigma_y 1e-3), median over {args.scenarios} scenarios:")
names = None
table = {k: [] for k in times}
for j in range(min(args.scenarios, len(w))):
    for k in times:
        info = identifiability(model, x[j, 0], w[j], u[j, :k])
        names = info["names"]
        table[k].append([info["std"][n] for n in names])
print("| k | " + " | ".join(names) + " |")
print("|---" * (len(names) + 1) + "|")
for k in times:
    print(f"| {k} | " + " | ".join(f"{v:.2g}" for v in np.median(table[k], axis=0)) + " |")

y = closed_loop_outputs(model, x, u, w)
width = np.asarray(model.x0_upper) - np.asarray(model.x0_lower)
filters = (
    KalmanSettings(sigma_y=0.05),
    KalmanSettings(sigma_y=1e-3),
    KalmanSettings(sigma_y=0.05, kind="ukf"),
    DEPLOYABLE_KALMAN,
)
for settings in filters:
    started = time.perf_counter()
    x_hat, w_hat = kalman_filter(model, settings).run(y, u)
    per_step = (time.perf_counter() - started) / y.shape[0] / y.shape[1]
    print(
        f"\n{settings.kind.upper()} sigma_y {settings.sigma_y:g}"
        + (f", MAP restarts at {settings.anchor_steps}" if settings.anchor_steps else "")
        + f" ({1e6 * per_step:.0f} µs per scenario and step,"
        f" batched): median |error| over {len(w)} scenarios"
    )
    print(
        "| k | "
        + " | ".join(f"{s} / box" for s in model.state_names)
        + " | "
        + " | ".join(f"{p} rel." for p in model.param_names)
        + " |"
    )
    print("|---" * (model.n_x + model.n_w + 1) + "|")
    for k in [0, *times]:
        ex = np.median(np.abs(x_hat[:, k] - x[:, k]) / width, axis=0)
        ew = np.median(np.abs(w_hat[:, k] / w - 1), axis=0)
        print(f"| {k} | " + " | ".join(f"{v:.3f}" for v in ex) + " | " + " | ".join(f"{v:.3f}" for v in ew) + " |")
