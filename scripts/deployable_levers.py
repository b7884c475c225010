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

The tail (what a certificate with no failure allowed sees):

    python scripts/deployable_levers.py --stores DIR --controller CONTROLLER_DIR --oracle \
        --tail 0.10,0.05 --save gaps.npz --configs "..."

``--controller``: the policy of an exported controller (``build_deployable``'s) instead of
fitting one; ``--tail``: after each row, the count of scenarios above each gap (or that broke
a bound), the 95th percentile, the max and the worst scenario ids; ``--oracle``: the same
policy on the true (x, w) beside them; ``--scenarios``: only these scenario ids
(comma-separated, or a range start:stop); ``--save``: every row's per-scenario gaps (npz).
"""

import argparse
from dataclasses import fields

import numpy as np

from closed_loop.certification import bounds_held
from closed_loop.controllers import Knowledge, OpenLoopReplay, PolicyFeedback, simulate_controllers
from closed_loop.estimation import KalmanSettings
from closed_loop.features import FeatureMap
from closed_loop.feedback import output_noise
from closed_loop.metrics import bootstrap_indices, gap_to_ideal, relative_gaps
from learning.export import load_controller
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
parser.add_argument("--controller", help="an exported controller's directory: its policy, not a fitted one")
parser.add_argument("--tail", help="','-separated gaps (0.10,0.05): failures above each, p95, max, worst ids")
parser.add_argument("--worst", type=int, default=10, help="how many worst scenario ids --tail prints")
parser.add_argument("--oracle", action="store_true", help="the same policy on the true (x, w) too")
parser.add_argument("--scenarios", help="scenario ids: 'a,b,c' or 'start:stop' (all by default)")
parser.add_argument("--save", help="an .npz file for every row's per-scenario gaps")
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


def scenario_ids(text: str, available: np.ndarray) -> list[int]:
    if ":" in text:
        start, stop = map(int, text.split(":"))
        return [int(s) for s in available if start <= s < stop]
    return [int(s) for s in text.split(",")]


ideal = TrajectoryStore(f"{args.stores}/{args.cloud}_ideal.zarr").load()
nominal = TrajectoryStore(f"{args.stores}/{args.cloud}_nominal.zarr").load()
if args.scenarios:
    chosen = scenario_ids(args.scenarios, ideal["scenario"].values)
    ideal, nominal = ideal.sel(scenario=chosen), nominal.sel(scenario=chosen)
if args.controller:
    controller = load_controller(args.controller)
    print(f"policy of (x, w, k): the exported controller {args.controller}")
else:
    train = TrajectoryStore(f"{args.stores}/train.zarr").load()
    controller, samples = fit_policy_on_store(train, PolicyDesign(leaves=args.leaves), 0, n_q=args.n_train)
    print(f"policy of (x, w, k): {samples} samples of the first {args.n_train} training scenarios")
horizon = ideal.sizes["time"] - 1
controllers = [OpenLoopReplay("nominal replay", nominal["u"].values[:, :horizon], Knowledge(x0=True))]
if args.oracle:
    controllers.append(PolicyFeedback("oracle (true x, w)", controller, FeatureMap("state+w+clock")))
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
plant = get_model(model)
bounds = (plant.lower_state_bounds, plant.upper_state_bounds, plant.input_lower, plant.input_upper)
thresholds = [float(t) for t in args.tail.split(",")] if args.tail else []
ids = ideal["scenario"].values
saved: dict[str, np.ndarray] = {"scenario": ids}


def print_tail(gaps: np.ndarray, broke: np.ndarray) -> None:
    counts = ", ".join(f"{int(np.sum((gaps > t) | broke))} > {100 * t:g} %" for t in thresholds)
    worst = np.argsort(-gaps)[: args.worst]
    print(
        f"    tail of {gaps.size}: {counts} (bounds broken {int(broke.sum())}); "
        f"p95 {100 * np.percentile(gaps, 95):.2f} %, max {100 * gaps.max():.2f} %; worst: "
        + " ".join(f"{ids[i]}:{100 * gaps[i]:.1f}" for i in worst)
    )


for name, run in runs.items():
    gap = gap_to_ideal(run.cost, ideal["cost"].values, indices=indices)
    advantage = replay - run.cost
    low, high = np.percentile(advantage[indices].mean(axis=1), [2.5, 97.5])
    print(
        f"| {name} | {100 * gap.mean:.2f} % [{100 * gap.ci[0]:.2f}, {100 * gap.ci[1]:.2f}] "
        f"| {advantage.mean():.3f} [{low:.3f}, {high:.3f}] | {1e6 * run.step_seconds.mean():.0f} µs |"
    )
    gaps = relative_gaps(run.cost, ideal["cost"].values)
    saved[name] = gaps
    if thresholds:
        print_tail(gaps, ~bounds_held(run.x, run.u, *bounds))
if args.save:
    np.savez(args.save, **saved)
