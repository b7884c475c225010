"""Full-information estimation of the state and the parameters from the outputs so far.

The plant is deterministic given (x0, w) and the inputs applied, so the state at step k
is a function of (x0, w): the estimator solves, at step k,

    min_{x0, theta}  sum_{i=0..k} ||(y_i - h(x_i, u_{i-1}, w)) / sigma_y||^2
                     + ||theta / w_sigma||^2 + rho ||(x0 - c) / (X0 box width)||^2
    s.t.             x_{i+1} = F(x_i, u_i, w),  w = (1 + theta) w0,  x0 in the X0 box,

with every output since t = 0 (full information, not a moving window: the horizon is
finite and short, and one NLP serves every k with a 0/1 mask on the residuals).  The
prior of w is the sampling law (w_i = (1 + nu_i) w0_i, nu_i ~ N(0, w_sigma_i)), the
arrival cost of x0 is the X0 box (a uniform prior) plus a tiny pull ``rho`` towards
its centre ``c`` that only decides the directions the outputs leave flat (at k = 0
everything but y_0).  ``sigma_y`` is the assumed output noise level: it weights the
outputs against the prior (the simulated outputs here are noise-free).

Single shooting: the only decision variables are (x0, theta), n_x + n_w of them, and
the trajectory is the same discrete plant as the NLP's and the closed loop's.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from optimal_control.compiled import compiled_nlp
from plants.discretization import output_function, rk4_step_function
from plants.model import PlantModel

# IPOPT's "search direction becomes too small" means no step can lower the objective at
# the working precision: with tol 1e-10 on noise-free outputs it is where a converged
# estimate ends up (measured: 22 of 100 warm-started estimates on the reactor).
_CONVERGED = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "Search_Direction_Becomes_Too_Small"}

DEFAULT_ESTIMATOR_IPOPT: dict = {"max_iter": 200, "tol": 1e-10, "print_level": 0, "sb": "yes"}


@dataclass
class Estimate:
    x0: np.ndarray  # (n_x,)
    w: np.ndarray  # (n_w,)
    x: np.ndarray  # (k+1, n_x): the state trajectory under the estimate, x[-1] = x_k
    succeeded: bool
    iterations: int


def _trajectory_function(model: PlantModel, dt: float, substeps: int, horizon: int) -> ca.Function:
    """(x0, w, u (n_u, N), u_before (n_u,)) -> states (n_x, N+1), outputs (n_y, N+1)."""
    step = rk4_step_function(model, dt, substeps)
    output = output_function(model)
    x = ca.SX.sym("x", model.n_x)
    u = ca.SX.sym("u", model.n_u)
    w = ca.SX.sym("w", model.n_w)
    advance = ca.Function("advance", [x, u, w], [step(x, u, w)])
    roll = advance.mapaccum("roll", horizon)
    x0 = ca.MX.sym("x0", model.n_x)
    wm = ca.MX.sym("w", model.n_w)
    us = ca.MX.sym("u", model.n_u, horizon)
    before = ca.MX.sym("u_before", model.n_u)
    states = ca.horzcat(x0, roll(x0, us, ca.repmat(wm, 1, horizon)))
    # y_i is measured under the input applied before i (the closed loop's convention).
    previous = ca.horzcat(before, us)
    outputs = output.map(horizon + 1)(states, previous, ca.repmat(wm, 1, horizon + 1))
    return ca.Function("trajectory", [x0, wm, us, before], [states, outputs])


class FullInformationEstimator:
    """One NLP for every k of a horizon-N run (masked residuals), solved by IPOPT."""

    def __init__(
        self,
        model: PlantModel,
        horizon: int | None = None,
        *,
        dt: float | None = None,
        substeps: int | None = None,
        sigma_y: float = 1e-3,
        x0_regularization: float = 1e-6,
        ipopt_options: dict | None = None,
        compile: bool = True,
    ):
        if sigma_y <= 0:
            raise ValueError(f"sigma_y: must be > 0, got {sigma_y}")
        if x0_regularization < 0:
            raise ValueError(f"x0_regularization: must be >= 0, got {x0_regularization}")
        self.model = model
        self.horizon = model.horizon if horizon is None else int(horizon)
        if self.horizon < 1:
            raise ValueError(f"horizon: must be >= 1, got {self.horizon}")
        self.dt = model.dt if dt is None else float(dt)
        self.substeps = model.substeps if substeps is None else int(substeps)
        self.sigma_y = float(sigma_y)
        m, n = model, self.horizon
        self.w0 = np.asarray(m.w_nominal, dtype=float)
        self.w_sigma = np.asarray(m.w_sigma, dtype=float)
        self.box_lower = np.asarray(m.x0_lower, dtype=float)
        self.box_upper = np.asarray(m.x0_upper, dtype=float)
        self.u_before = 0.5 * (np.asarray(m.input_lower, dtype=float) + np.asarray(m.input_upper, dtype=float))
        self.trajectory = _trajectory_function(m, self.dt, self.substeps, n)

        z = ca.MX.sym("z", m.n_x + m.n_w)
        x0, theta = z[: m.n_x], z[m.n_x :]
        w = ca.DM(self.w0) * (1 + theta)
        us = ca.MX.sym("u", m.n_u, n)
        ys = ca.MX.sym("y", m.n_y, n + 1)
        mask = ca.MX.sym("mask", 1, n + 1)
        _, predicted = self.trajectory(x0, w, us, ca.DM(self.u_before))
        residual = (ys - predicted) / self.sigma_y
        centre = 0.5 * (self.box_lower + self.box_upper)
        width = np.maximum(self.box_upper - self.box_lower, 1e-12)
        objective = (
            ca.sum2(mask * ca.sum1(residual**2))
            + ca.sumsqr(theta / ca.DM(self.w_sigma))
            + x0_regularization * ca.sumsqr((x0 - ca.DM(centre)) / ca.DM(width))
        )
        nlp = {"x": z, "p": ca.vertcat(ca.vec(us), ca.vec(ys), mask.T), "f": objective}
        options = {
            "print_time": False,
            "error_on_fail": False,
            "ipopt": {**DEFAULT_ESTIMATOR_IPOPT, **(ipopt_options or {})},
        }
        # Compiled like the OCP (optimal_control.compiled: cached on disk by the code's hash);
        # the virtual machine without a C compiler or with compile=False.
        library = compiled_nlp(nlp, "full_information", "ipopt") if compile else None
        self._solver = ca.nlpsol("full_information", "ipopt", library or nlp, options)
        # theta > -1 keeps w > 0 (the sampling law's support); a margin keeps the rates finite.
        self._lbz = np.concatenate([self.box_lower, np.full(m.n_w, -0.95)])
        self._ubz = np.concatenate([self.box_upper, np.full(m.n_w, 10.0)])

    def prior_guess(self) -> tuple[np.ndarray, np.ndarray]:
        return 0.5 * (self.box_lower + self.box_upper), self.w0.copy()

    def estimate(self, y: np.ndarray, u: np.ndarray, guess: tuple[np.ndarray, np.ndarray] | None = None) -> Estimate:
        """Estimate from y_0..y_k (k+1, n_y) and u_0..u_{k-1} (k, n_u), k <= N.

        ``guess`` (x0, w): where IPOPT starts (e.g. the previous estimate); the prior
        mean by default."""
        m, n = self.model, self.horizon
        y = np.asarray(y, dtype=float).reshape(-1, m.n_y)
        u = np.asarray(u, dtype=float).reshape(-1, m.n_u)
        k = y.shape[0] - 1
        if not 0 <= k <= n or u.shape[0] != k:
            raise ValueError(
                f"y, u: need k+1 outputs and k inputs with k in [0, {n}], "
                f"got {y.shape[0]} outputs and {u.shape[0]} inputs"
            )
        # Past step k the inputs are unknown and the residuals masked; hold the last
        # input there so the masked tail stays an ordinary trajectory (finite).
        tail = u[-1:] if k > 0 else self.u_before[None]
        u_full = np.concatenate([u, np.repeat(tail, n - k, axis=0)])
        y_full = np.concatenate([y, np.zeros((n - k, m.n_y))])
        mask = (np.arange(n + 1) <= k).astype(float)
        x0_guess, w_guess = self.prior_guess() if guess is None else guess
        z0 = np.concatenate([np.clip(x0_guess, self.box_lower, self.box_upper), np.asarray(w_guess) / self.w0 - 1])
        z0 = np.clip(z0, self._lbz, self._ubz)
        p = np.concatenate([u_full.T.reshape(-1, order="F"), y_full.T.reshape(-1, order="F"), mask])
        result = self._solver(x0=z0, p=p, lbx=self._lbz, ubx=self._ubz)
        stats = self._solver.stats()
        z = np.asarray(result["x"]).reshape(-1)
        x0_hat, w_hat = z[: m.n_x], self.w0 * (1 + z[m.n_x :])
        states, _ = self.trajectory(x0_hat, w_hat, u_full.T, self.u_before)
        states = np.asarray(states).T[: k + 1]
        succeeded = str(stats.get("return_status")) in _CONVERGED
        return Estimate(
            x0=x0_hat,
            w=w_hat,
            x=states,
            succeeded=succeeded and bool(np.all(np.isfinite(z))),
            iterations=int(stats.get("iter_count", 0)),
        )


def output_sensitivity(
    model: PlantModel,
    x0: np.ndarray,
    w: np.ndarray,
    u: np.ndarray,
    *,
    dt: float | None = None,
    substeps: int | None = None,
) -> np.ndarray:
    """d(y_0..y_N)/d(x0, w / w0), ((N+1) n_y, n_x + n_w), along the inputs u (N, n_u).

    Parameters are relative (w = (1 + theta) w0, derivative in theta) so the columns
    compare on the sampling law's scale."""
    u = np.asarray(u, dtype=float).reshape(-1, model.n_u)
    n = u.shape[0]
    trajectory = _trajectory_function(
        model, model.dt if dt is None else dt, model.substeps if substeps is None else substeps, n
    )
    w0 = np.asarray(model.w_nominal, dtype=float)
    z = ca.MX.sym("z", model.n_x + model.n_w)
    before = 0.5 * (np.asarray(model.input_lower, dtype=float) + np.asarray(model.input_upper, dtype=float))
    _, outputs = trajectory(z[: model.n_x], ca.DM(w0) * (1 + z[model.n_x :]), ca.DM(u.T), ca.DM(before))
    jacobian = ca.Function("output_sensitivity", [z], [ca.jacobian(ca.vec(outputs.T), z)])
    point = np.concatenate([np.asarray(x0, dtype=float), np.asarray(w, dtype=float) / w0 - 1])
    return np.asarray(jacobian(point))


def identifiability(model: PlantModel, x0, w, u, *, sigma_y: float = 1e-3) -> dict:
    """Local identifiability of (x0, theta) from the outputs along u, noise level sigma_y.

    Returns the singular values of the output sensitivity (a zero one is a direction
    the outputs cannot see), and each unknown's Cramer-Rao standard deviation from the
    outputs alone (no prior; inf where the Fisher matrix is singular)."""
    jac = output_sensitivity(model, x0, w, u)
    singular = np.linalg.svd(jac, compute_uv=False)
    fisher = jac.T @ jac / sigma_y**2
    try:
        covariance = np.linalg.inv(fisher)
        std = np.sqrt(np.clip(np.diag(covariance), 0, None))
    except np.linalg.LinAlgError:
        std = np.full(jac.shape[1], np.inf)
    names = [*model.state_names, *(f"{p}/{p}0" for p in model.param_names)]
    return {
        "names": names,
        "singular_values": singular,
        "std": dict(zip(names, std, strict=True)),
        "condition": float(singular[0] / max(singular[-1], 1e-300)),
    }
