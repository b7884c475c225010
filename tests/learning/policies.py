"""A small forest policy of the reactor's estimate+clock features for the export tests: fitted
on a smooth function of features spread over the X0 box, the prior of w and the clock, so that
its input changes with every feature (a difference in the estimate shows in the inputs)."""

import numpy as np

from closed_loop.estimation import KalmanSettings
from learning.learners import FittedController, PolicyDesign, fit_policy

HORIZON = 40
# Restarts at 8 and 20 (each spread over 6 steps), ending before the last step of HORIZON.
KALMAN = KalmanSettings(sigma_y=0.05, anchor_steps=(8, 20), anchor_sigma_y=1e-3)


def synthetic_policy(model, *, trees: int = 5, leaves: int = 300, seed: int = 0) -> FittedController:
    rng = np.random.default_rng(seed)
    lower, upper = np.asarray(model.x0_lower), np.asarray(model.x0_upper)
    count = 4000
    features = np.concatenate(
        [
            rng.uniform(lower - 0.5 * (upper - lower), upper + 0.5 * (upper - lower), size=(count, model.n_x)),
            rng.normal(0, 0.3, size=(count, model.n_w)),
            rng.uniform(0, HORIZON, size=(count, 1)),
        ],
        axis=1,
    )
    scale = np.concatenate([upper - lower, np.full(model.n_w, 0.3), [HORIZON]])
    weights = rng.normal(size=features.shape[1])
    u_low, u_high = np.asarray(model.input_lower, dtype=float), np.asarray(model.input_upper, dtype=float)
    target = u_low[0] + (u_high[0] - u_low[0]) / (1 + np.exp(-((features - features.mean(0)) / scale) @ weights))
    return fit_policy(
        features,
        target[:, None],
        design=PolicyDesign(kalman=KALMAN, trees=trees, leaves=leaves),
        model_name=model.name,
        input_lower=u_low,
        input_upper=u_high,
        seed=seed,
        n_jobs=1,
    )
