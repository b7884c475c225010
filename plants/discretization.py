"""The discrete-time plant: one sampling period of the continuous dynamics.

The same CasADi function is used inside the NLP (multiple shooting), by the
open-loop re-simulation and by the closed-loop simulator, so the three never
disagree about what the plant does.  The scheme is classical RK4 with
``substeps`` equal steps per period under a piecewise-constant input; the number of
substeps is a property of the model, proven per model against scipy's Radau.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from plants.model import PlantModel


def rk4_step_function(model: PlantModel, dt: float, substeps: int) -> ca.Function:
    """``F(x, u, w) -> x_next`` over one period ``dt``, RK4 with ``substeps`` steps."""
    x = ca.SX.sym("x", model.n_x)
    u = ca.SX.sym("u", model.n_u)
    w = ca.SX.sym("w", model.n_w)
    f = ca.Function("f", [x, u, w], [model.dynamics(x, u, w)])
    h = dt / substeps
    x_next = x
    for _ in range(substeps):
        k1 = f(x_next, u, w)
        k2 = f(x_next + h / 2 * k1, u, w)
        k3 = f(x_next + h / 2 * k2, u, w)
        k4 = f(x_next + h * k3, u, w)
        x_next = x_next + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("step", [x, u, w], [x_next], ["x", "u", "w"], ["x_next"])


def output_function(model: PlantModel) -> ca.Function:
    x = ca.SX.sym("x", model.n_x)
    u = ca.SX.sym("u", model.n_u)
    w = ca.SX.sym("w", model.n_w)
    return ca.Function("h", [x, u, w], [model.output(x, u, w)])


def stage_cost_function(model: PlantModel) -> ca.Function:
    x = ca.SX.sym("x", model.n_x)
    u = ca.SX.sym("u", model.n_u)
    w = ca.SX.sym("w", model.n_w)
    return ca.Function("l", [x, u, w], [model.stage_cost(x, u, w)])


class BatchPlant:
    """Numeric, vectorized plant: advance, measure and cost a batch of scenarios.

    CasADi functions are built once per (model, dt, substeps) and mapped over the
    batch, so a step of B scenarios is one call.  Arrays are (batch, dim).
    """

    def __init__(self, model: PlantModel, dt: float | None = None, substeps: int | None = None):
        self.model = model
        self.dt = model.dt if dt is None else dt
        self.substeps = model.substeps if substeps is None else substeps
        self._step = rk4_step_function(model, self.dt, self.substeps)
        self._output = output_function(model)
        self._cost = stage_cost_function(model)
        self._mapped: dict[int, tuple[ca.Function, ca.Function, ca.Function]] = {}
        self._rollouts: dict[tuple[int, int], ca.Function] = {}

    def _functions(self, batch: int):
        if batch not in self._mapped:
            self._mapped[batch] = (
                self._step.map(batch),
                self._output.map(batch),
                self._cost.map(batch),
            )
        return self._mapped[batch]

    def step(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        step, _, _ = self._functions(x.shape[0])
        return np.asarray(step(x.T, u.T, w.T)).T.reshape(x.shape)

    def measure(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        _, output, _ = self._functions(x.shape[0])
        return np.asarray(output(x.T, u.T, w.T)).T.reshape(x.shape[0], self.model.n_y)

    def stage_cost(self, x_next: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        _, _, cost = self._functions(x_next.shape[0])
        return np.asarray(cost(x_next.T, u.T, w.T)).reshape(x_next.shape[0])

    def _rollout(self, batch: int, horizon: int) -> ca.Function:
        """One call for a whole open-loop trajectory of a batch (``mapaccum`` over time):
        the same step, output and cost functions as :meth:`step` and friends, without a
        Python round trip per time step."""
        key = (batch, horizon)
        if key not in self._rollouts:
            m = self.model
            x = ca.SX.sym("x", m.n_x)
            u = ca.SX.sym("u", m.n_u)
            w = ca.SX.sym("w", m.n_w)
            x_next = self._step(x, u, w)
            one = ca.Function("advance", [x, u, w], [x_next, self._output(x, u, w), self._cost(x_next, u, w)])
            self._rollouts[key] = one.map(batch).mapaccum("rollout", horizon, [0], [0])
        return self._rollouts[key]

    def simulate(self, x0: np.ndarray, u: np.ndarray, w: np.ndarray):
        """Open-loop trajectories of a batch: x0 (B, n_x), u (B, N, n_u), w (B, n_w).

        Returns ``x`` (B, N+1, n_x), ``y`` (B, N+1, n_y) with the output at each time
        measured under the input applied from then on (the last one under the last
        input, which only matters for models whose output depends on u), and the
        horizon cost (B,).
        """
        batch, horizon = u.shape[0], u.shape[1]
        n_x, n_y = self.model.n_x, self.model.n_y
        # Columns of the rollout's inputs and outputs: time-major, then scenario.
        u_cols = np.transpose(u, (2, 1, 0)).reshape(u.shape[2], horizon * batch)
        x_next, y_cols, cost_cols = self._rollout(batch, horizon)(
            np.asarray(x0, dtype=float).T, u_cols, np.tile(np.asarray(w, dtype=float).T, horizon)
        )
        x = np.empty((batch, horizon + 1, n_x))
        y = np.empty((batch, horizon + 1, n_y))
        x[:, 0] = x0
        x[:, 1:] = np.asarray(x_next).reshape(n_x, horizon, batch).transpose(2, 1, 0)
        y[:, :horizon] = np.asarray(y_cols).reshape(n_y, horizon, batch).transpose(2, 1, 0)
        y[:, horizon] = self.measure(x[:, horizon], u[:, horizon - 1], w)
        cost = np.asarray(cost_cols).reshape(horizon, batch).sum(axis=0)
        return x, y, cost


@lru_cache(maxsize=16)
def batch_plant(model: PlantModel, dt: float, substeps: int) -> BatchPlant:
    """A cached :class:`BatchPlant`: building CasADi functions once per process."""
    return BatchPlant(model, dt, substeps)
