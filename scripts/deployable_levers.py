"""The filter levers of docs/deployable.md: the policy of (x, w, k) fitted on a training
store, fed by each Kalman filter configuration given, on a selection cloud.

    python scripts/deployable_levers.py --stores DIR --n-train 2000 \\
        --configs "sigma_y=0.03;sigma_y=0.05;sigma_y=0.05,kind=ukf;sigma_y=0.05,anchor_steps=20/40/80/160"

DIR holds train.zarr and the cloud's <cloud>_ideal.zarr / <cloud>_nominal.zarr (default
cloud: sel).  A configuration names KalmanSettings' fields; anchor_steps as steps joined
by '/' (20/40/80/160) or a range start:stop:step (25:250:25).  --output-noise adds
measurement noise (seed 7).  Prints one row per configuration: mean gap to J* [95 % CI],
mean J_replay - J [95 % CI] and the filter's time per step and scenario in the batched
closed loop.
"""

import argparse
from dataclasses import fields

import numpy as np

from closed_loop.controllers import Knowledge, OpenLoopReplay, PolicyFeedback, simulate_controllers
from closed_loop.estimation import KalmanSettings
from closed_loop.features import FeatureMap
from closed_loop.feedback import output_noise
from closed_loop.metrics import bootstrap_indices, gap_to_ideal
from learning.learners import PolicyDesign
from plants.model import get_model
from storage.store import TrajectoryStore
from tasks.evaluation import fit_policy_on_store

parser = argparse.ArgumentParser()
parser.add_argument("--stores", required=True)
parser.add_argument("--cloud", default="sel")
parser.add_argument("--n-train", type=int, default=400)
parser.add_argument("--leaves", type=int, default=5000)
parser.add_argument("--configs", required=True, help="';'-separated 'field=value,...' of KalmanSettings")
parser.add_argument("--output-noise", type=float, default=0.0, help="std of the measurement noise (seed 7)")
args = parser.parse_args()


def settings_from(text: str) -> KalmanSettings:
    types = {f.name: f.type for f in fields(KalmanSettings)}
    values: dict = {}
    for item in text.split(","):
        name, value = item.split("=")
        if name not in types:
            raise SystemExit(f"--configs: {name!r} is not a KalmanSettings field ({', '.join(types)})")
        if name == "anchor_steps":
            values[name] = (
                tuple(range(*map(int, value.split(":")))) if ":" in value else tuple(map(int, value.split("/")))
            )
        elif types[name] == "str":
            values[name] = value
        elif types[name] == "int":
            values[name] = int(value)
        else:
            values[name] = float(value)
    return KalmanSettings(**values)


train = TrajectoryStore(f"{args.stores}/train.zarr").load()
ideal = TrajectoryStore(f"{args.stores}/{args.cloud}_ideal.zarr").load()
nominal = TrajectoryStore(f"{args.stores}/{args.cloud}_nominal.zarr").load()
controller, samples = fit_policy_on_store(train, PolicyDesign(leaves=args.leaves), 0, n_q=args.n_train)
print(f"policy of (x, w, k): {samples} samples of the first {args.n_train} training scenarios")
horizon = ideal.sizes["time"] - 1
controllers = [OpenLoopReplay("nominal replay", nominal["u"].values[:, :horizon], Knowledge(x0=True))]
for text in args.configs.split(";"):
    controllers.append(PolicyFeedback(text, controller, FeatureMap("estimate+clock", M=0, kalman=settings_from(text))))
model = controller.model_name
runs = simulate_controllers(
    get_model(model),
    controllers,
    ideal["x0"].values,
    ideal["w"].values,
    horizon=horizon,
    output_noise=(
        output_noise(args.output_noise, 7, ideal["scenario"].values, horizon, ideal.sizes["output"])
        if args.output_noise > 0
        else None
    ),
)
indices = bootstrap_indices(ideal.sizes["scenario"])
replay = runs["nominal replay"].cost
for name, run in runs.items():
    gap = gap_to_ideal(run.cost, ideal["cost"].values, indices=indices)
    advantage = replay - run.cost
    low, high = np.percentile(advantage[indices].mean(axis=1), [2.5, 97.5])
    print(
        f"| {name} | {100 * gap.mean:.2f} % [{100 * gap.ci[0]:.2f}, {100 * gap.ci[1]:.2f}] "
        f"| {advantage.mean():.3f} [{low:.3f}, {high:.3f}] | {1e6 * run.step_seconds.mean():.0f} µs |"
    )
