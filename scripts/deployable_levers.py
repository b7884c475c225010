"""The filter levers of docs/deployable.md: the policy of (x, w, k) fitted on a training
store, fed by each Kalman filter configuration given, on a selection cloud.

    python scripts/deployable_levers.py --stores DIR --n-train 2000 \\
        --configs "sigma_y=0.03;sigma_y=0.05;sigma_y=0.05,kind=ukf"

DIR holds train.zarr and the cloud's <cloud>_ideal.zarr / <cloud>_nominal.zarr (default
cloud: sel).  Prints one row per configuration: mean gap to J* [95 % CI] and mean
J_replay - J [95 % CI].
"""

import argparse

import numpy as np

from closed_loop.controllers import Knowledge, OpenLoopReplay, PolicyFeedback, simulate_controllers
from closed_loop.estimation import KalmanSettings
from closed_loop.features import FeatureMap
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
args = parser.parse_args()

train = TrajectoryStore(f"{args.stores}/train.zarr").load()
ideal = TrajectoryStore(f"{args.stores}/{args.cloud}_ideal.zarr").load()
nominal = TrajectoryStore(f"{args.stores}/{args.cloud}_nominal.zarr").load()
controller, samples = fit_policy_on_store(train, PolicyDesign(leaves=args.leaves), 0, n_q=args.n_train)
print(f"policy of (x, w, k): {samples} samples of the first {args.n_train} training scenarios")
horizon = ideal.sizes["time"] - 1
controllers = [OpenLoopReplay("nominal replay", nominal["u"].values[:, :horizon], Knowledge(x0=True))]
for text in args.configs.split(";"):
    fields = dict(item.split("=") for item in text.split(","))
    kalman = KalmanSettings(**{k: v if k in ("kind", "parametrization") else float(v) for k, v in fields.items()})
    controllers.append(PolicyFeedback(text, controller, FeatureMap("estimate+clock", M=0, kalman=kalman)))
model = controller.model_name
runs = simulate_controllers(
    get_model(model),
    controllers,
    ideal["x0"].values,
    ideal["w"].values,
    horizon=horizon,
)
indices = bootstrap_indices(ideal.sizes["scenario"])
replay = runs["nominal replay"].cost
for name, run in runs.items():
    gap = gap_to_ideal(run.cost, ideal["cost"].values, indices=indices)
    advantage = replay - run.cost
    low, high = np.percentile(advantage[indices].mean(axis=1), [2.5, 97.5])
    print(
        f"| {name} | {100 * gap.mean:.2f} % [{100 * gap.ci[0]:.2f}, {100 * gap.ci[1]:.2f}] "
        f"| {advantage.mean():.3f} [{low:.3f}, {high:.3f}] |"
    )
