"""Why the deployable filter's MAP restarts are solved by least squares, not IPOPT: the
(x, w, k) policy on the CE output NMPC's own full-information estimator
(closed_loop.estimation.FullInformationEstimator, IPOPT over a masked horizon-long NLP)
every K steps, the EKF restarted from it, on a selection cloud; and the cost of one solve.

    python scripts/ipopt_restart_study.py --stores DIR [--n 20] [--every 25]

DIR holds train.zarr and <cloud>_ideal.zarr / <cloud>_nominal.zarr (default cloud: sel).
"""

import argparse
import time

import numpy as np

from closed_loop.controllers import Controller, Knowledge, OpenLoopReplay, PolicyFeedback, simulate_controllers
from closed_loop.estimation import FullInformationEstimator, KalmanSettings, kalman_filter
from closed_loop.features import FeatureMap
from closed_loop.metrics import bootstrap_indices, gap_to_ideal
from learning.learners import PolicyDesign
from plants.model import get_model
from storage.store import TrajectoryStore
from tasks.evaluation import fit_policy_on_store

parser = argparse.ArgumentParser()
parser.add_argument("--stores", required=True)
parser.add_argument("--cloud", default="sel")
parser.add_argument("--n", type=int, default=20, help="first n scenarios of the cloud")
parser.add_argument("--every", type=int, default=25, help="steps between full-information estimates")
parser.add_argument("--n-train", type=int, default=2000)
args = parser.parse_args()

train = TrajectoryStore(f"{args.stores}/train.zarr").load()
ideal = TrajectoryStore(f"{args.stores}/{args.cloud}_ideal.zarr").load().isel(scenario=slice(0, args.n))
nominal = TrajectoryStore(f"{args.stores}/{args.cloud}_nominal.zarr").load().isel(scenario=slice(0, args.n))
policy, _ = fit_policy_on_store(train, PolicyDesign(), 0, n_q=args.n_train)
model = get_model(policy.model_name)
horizon = ideal.sizes["time"] - 1
w0 = np.asarray(model.w_nominal, dtype=float)
kalman = KalmanSettings(sigma_y=0.05)


class IpoptRestartedPolicy(Controller):
    """The policy on an EKF whose estimate is replaced by the IPOPT full-information one every K steps."""

    name, knows = "EKF restarted from IPOPT's full-information estimate", Knowledge()

    def start(self, model, horizon, batch):
        self.batch = batch
        self.estimator = FullInformationEstimator(model, horizon, sigma_y=1e-3)
        self.filter = kalman_filter(model, kalman)
        self.filter.start(batch)
        self.guesses: list = [None] * batch
        self.solve_seconds: list[float] = []

    def act(self, observation):
        k = observation.k
        if k > 0:
            self.filter.predict(observation.u[:, k - 1])
        self.filter.update(observation.y[:, k])
        if k > 0 and k % args.every == 0:
            for j in range(self.batch):
                started = time.perf_counter()
                estimate = self.estimator.estimate(observation.y[j], observation.u[j], guess=self.guesses[j])
                self.solve_seconds.append(time.perf_counter() - started)
                self.guesses[j] = (estimate.x0, estimate.w)
                self.filter.z[j] = np.concatenate([estimate.x[-1], np.log(estimate.w / w0)])
        features = np.concatenate([self.filter.x, self.filter.w / w0 - 1, np.full((self.batch, 1), float(k))], axis=1)
        return np.asarray(policy(features)).reshape(self.batch, model.n_u)


restarted = IpoptRestartedPolicy()
controllers = [
    OpenLoopReplay("nominal replay", nominal["u"].values[:, :horizon], Knowledge(x0=True)),
    PolicyFeedback("EKF alone", policy, FeatureMap("estimate+clock", M=0, kalman=kalman)),
    restarted,
]
runs = simulate_controllers(model, controllers, ideal["x0"].values, ideal["w"].values, horizon=horizon)
indices = bootstrap_indices(ideal.sizes["scenario"])
for name, run in runs.items():
    gap = gap_to_ideal(run.cost, ideal["cost"].values, indices=indices)
    print(f"| {name} | {100 * gap.mean:.2f} % [{100 * gap.ci[0]:.2f}, {100 * gap.ci[1]:.2f}] |")
seconds = np.asarray(restarted.solve_seconds)
print(f"IPOPT full-information solve: median {1e3 * np.median(seconds):.0f} ms, mean {1e3 * seconds.mean():.0f} ms")
