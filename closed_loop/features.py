"""Feature maps: what a learned feedback sees at step k, one definition for the training
set (over stored trajectories) and for the closed loop (step by step).

* ``window``: the paper's ``[y_k, ..., y_(k-M)]`` (padded with y_0 before k = M, as the
  closed loop's ``pad`` warm-up does);
* ``window+clock``: the same and the time index k;
* ``state+w+clock``: the state x_k, the relative parameters theta = w / w0 - 1 and k.
  By the principle of optimality the ideal OCP's input at k is an exact function of
  (x_k, w, k), so every stored optimal trajectory labels this policy without error; on
  line it needs the state and w (an oracle, the upper bound of what estimation allows);
* ``estimate+clock``: (x_k, theta) as :class:`~closed_loop.estimation.ExtendedKalmanFilter`
  estimates them from the outputs so far, and k: an output feedback.

Outputs are taken the closed loop's way: y_k measured under the input applied before k
(the middle of U at k = 0), recomputed from the stored states, so a training feature is
exactly what the controller would compute on the same trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from closed_loop.estimation import KalmanSettings, kalman_filter
from closed_loop.windows import output_windows, window_feature_names
from plants.discretization import batch_plant
from plants.model import PlantModel

FEATURE_MAPS = ("window", "window+clock", "state+w+clock", "estimate+clock")


@dataclass(frozen=True)
class FeatureMap:
    """A named feature map and its settings (M: the window maps' length)."""

    name: str = "window"
    M: int = 10
    kalman: KalmanSettings = field(default_factory=KalmanSettings)

    def __post_init__(self) -> None:
        if self.name not in FEATURE_MAPS:
            raise ValueError(f"feature_map: must be one of {', '.join(FEATURE_MAPS)}; got {self.name!r}")
        if isinstance(self.M, bool) or not isinstance(self.M, (int, np.integer)) or self.M < 0:
            raise ValueError(f"M: must be an integer >= 0, got {self.M!r}")

    @property
    def needs_state_and_w(self) -> bool:
        return self.name == "state+w+clock"

    @property
    def clock(self) -> bool:
        return self.name != "window"

    def names(self, model: PlantModel) -> list[str]:
        if self.name.startswith("window"):
            base = window_feature_names(model.output_names, self.M)
        else:
            prefix = "" if self.needs_state_and_w else "estimated "
            base = [f"{prefix}{s}" for s in model.state_names]
            base += [f"{prefix}{p}/{p}0 - 1" for p in model.param_names]
        return base + (["k"] if self.clock else [])

    def describe(self) -> dict:
        return {"name": self.name, "M": int(self.M), "kalman": self.kalman.describe()}


def closed_loop_outputs(model: PlantModel, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """y_k = h(x_k, u_(k-1), w) for k = 0..N, the middle of U before t = 0: x (S, N+1, n_x),
    u (S, N, n_u), w (S, n_w) -> (S, N+1, n_y)."""
    plant = batch_plant(model, model.dt, model.substeps)
    middle = 0.5 * (np.asarray(model.input_lower, dtype=float) + np.asarray(model.input_upper, dtype=float))
    before = np.concatenate([np.broadcast_to(middle, (x.shape[0], 1, model.n_u)), u], axis=1)
    return np.stack([plant.measure(x[:, k], before[:, k], w) for k in range(x.shape[1])], axis=1)


def trajectory_features(
    feature_map: FeatureMap,
    model: PlantModel,
    x: np.ndarray,
    u: np.ndarray,
    w: np.ndarray,
    y: np.ndarray | None = None,
) -> np.ndarray:
    """Features at k = 0..N-1 of trajectories x (S, N+1, n_x) under inputs u (S, N, n_u)
    and parameters w (S, n_w): (S, N, F).  ``y``: the outputs the controller saw (the
    closed loop's convention, e.g. with measurement noise); recomputed from x if None."""
    x, u, w = (np.asarray(a, dtype=float) for a in (x, u, w))
    horizon = u.shape[1]
    if y is None:
        y = closed_loop_outputs(model, x, u, w)
    clock = np.broadcast_to(np.arange(horizon, dtype=float)[None, :, None], (x.shape[0], horizon, 1))
    if feature_map.name.startswith("window"):
        M = feature_map.M
        padded = np.concatenate([np.repeat(y[:, :1], M, axis=1), y[:, :horizon]], axis=1)
        features = output_windows(padded, M)
    elif feature_map.needs_state_and_w:
        theta = np.asarray(w) / np.asarray(model.w_nominal, dtype=float) - 1
        features = np.concatenate(
            [x[:, :horizon], np.broadcast_to(theta[:, None], (x.shape[0], horizon, model.n_w))], axis=2
        )
    else:
        x_hat, w_hat = kalman_filter(model, feature_map.kalman).run(y[:, :horizon], u[:, : horizon - 1])
        theta = w_hat / np.asarray(model.w_nominal, dtype=float) - 1
        features = np.concatenate([x_hat, theta], axis=2)
    if feature_map.clock:
        features = np.concatenate([features, clock], axis=2)
    return features


class OnlineFeatures:
    """The same features step by step in a closed loop, for a batch of scenarios."""

    def __init__(self, feature_map: FeatureMap, model: PlantModel):
        self.feature_map, self.model = feature_map, model
        self.w0 = np.asarray(model.w_nominal, dtype=float)
        self.middle = 0.5 * (np.asarray(model.input_lower, dtype=float) + np.asarray(model.input_upper, dtype=float))
        self.filter = kalman_filter(model, feature_map.kalman) if feature_map.name == "estimate+clock" else None

    def start(self, batch: int) -> None:
        if self.filter is not None:
            self.filter.start(batch)

    def at(
        self, k: int, y: np.ndarray, u: np.ndarray, x: np.ndarray | None = None, w: np.ndarray | None = None
    ) -> np.ndarray:
        """Features at step k from y_0..y_k (B, k+1, n_y) and the applied u_0..u_(k-1)
        (B, k, n_u); the state x_k (B, n_x) and w (B, n_w) for ``state+w+clock`` only."""
        name, batch = self.feature_map.name, y.shape[0]
        if name.startswith("window"):
            M = self.feature_map.M
            history = y[:, max(k - M, 0) : k + 1]
            if k < M:
                history = np.concatenate([np.repeat(y[:, :1], M - k, axis=1), history], axis=1)
            features = output_windows(history, M)[:, 0]
        elif self.feature_map.needs_state_and_w:
            if x is None or w is None:
                raise ValueError("state+w+clock: needs the state and w (an oracle controller)")
            features = np.concatenate([x, w / self.w0 - 1], axis=1)
        else:
            return self.from_estimate(k, y[:, k], u[:, k - 1] if k > 0 else None)
        if self.feature_map.clock:
            features = np.concatenate([features, np.full((batch, 1), float(k))], axis=1)
        return features

    def from_estimate(self, k: int, y_k: np.ndarray, u_before: np.ndarray | None) -> np.ndarray:
        """``estimate+clock`` at step k from y_k (B, n_y) and the input applied at k - 1
        (None at k = 0): the filter advances under it, then corrects with y_k."""
        kalman = self.filter
        if kalman is None:
            raise ValueError(f"from_estimate: the {self.feature_map.name!r} feature map has no estimator")
        if u_before is not None:
            kalman.predict(u_before)
        kalman.update(y_k)
        theta = kalman.w / self.w0 - 1
        return np.concatenate([kalman.x, theta, np.full((y_k.shape[0], 1), float(k))], axis=1)
