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
from scipy.optimize import least_squares

from optimal_control.compiled import compiled_function, compiled_nlp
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


@dataclass(frozen=True)
class KalmanSettings:
    """Tuning of :class:`ExtendedKalmanFilter`, in the units of the sampling law.

    ``sigma_y``: the assumed output noise (std, in output units; > 0 even for exact
    outputs, where it is the filter's trust in them); ``q_state``: process noise on each
    state per step, as a fraction of the X0 box's width; ``q_param``: process noise on
    each parameter's coordinate per step (0: constant parameters); ``parametrization``:
    the filter's coordinate of w, ``log`` (phi = log(w / w0): w > 0 for any phi, and a
    rate constant's multiplicative uncertainty becomes additive) or ``relative``
    (theta = w / w0 - 1, the sampling law's own).

    ``anchor_steps``: the steps k at which the filter restarts from the maximum a posteriori
    estimate of (x_0, w) given every output so far (:class:`MapAnchor`; empty: never), whose
    residuals are weighted by ``anchor_sigma_y`` (the sensor's noise std; for exact outputs
    the small trust the CE NMPC's estimator puts in them), solved in at most
    ``anchor_evaluations`` residual evaluations; ``anchor_covariance``: the restarted
    filter's covariance, the solution's ``posterior`` or the ``filter``'s own."""

    sigma_y: float = 1e-3
    q_state: float = 1e-4
    q_param: float = 0.0
    parametrization: str = "log"
    kind: str = "ekf"  # "ekf": linearized; "ukf": unscented (2 n + 1 sigma points, no Jacobian)
    anchor_steps: tuple[int, ...] = ()
    anchor_sigma_y: float = 1e-3
    anchor_evaluations: int = 30
    anchor_covariance: str = "posterior"

    def __post_init__(self) -> None:
        if not (np.isfinite(self.sigma_y) and self.sigma_y > 0):
            raise ValueError(f"sigma_y: must be finite and > 0, got {self.sigma_y!r}")
        for name in ("q_state", "q_param"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: must be finite and >= 0, got {value!r}")
        steps = tuple(int(k) for k in self.anchor_steps)
        if any(k < 1 for k in steps) or list(steps) != sorted(set(steps)):
            raise ValueError(f"anchor_steps: must be increasing steps >= 1, got {self.anchor_steps!r}")
        object.__setattr__(self, "anchor_steps", steps)
        if not (np.isfinite(self.anchor_sigma_y) and self.anchor_sigma_y > 0):
            raise ValueError(f"anchor_sigma_y: must be finite and > 0, got {self.anchor_sigma_y!r}")
        if isinstance(self.anchor_evaluations, bool) or int(self.anchor_evaluations) < 1:
            raise ValueError(f"anchor_evaluations: must be an integer >= 1, got {self.anchor_evaluations!r}")
        if self.anchor_covariance not in ("posterior", "filter"):
            raise ValueError(f"anchor_covariance: must be 'posterior' or 'filter', got {self.anchor_covariance!r}")
        if self.kind not in ("ekf", "ukf"):
            raise ValueError(f"kind: must be 'ekf' or 'ukf', got {self.kind!r}")
        if self.parametrization not in PARAMETRIZATIONS:
            raise ValueError(
                f"parametrization: must be one of {', '.join(PARAMETRIZATIONS)}; got {self.parametrization!r}"
            )

    def describe(self) -> dict:
        """The settings as JSON values (what an export or a manifest records)."""
        return {**vars(self), "anchor_steps": list(self.anchor_steps)}


PARAMETRIZATIONS = ("log", "relative")


def parameters_from(coordinate, w0, parametrization: str):
    """w from the filter's coordinate of it (numpy or CasADi)."""
    if parametrization == "log":
        return w0 * (np.exp(coordinate) if isinstance(coordinate, np.ndarray) else ca.exp(coordinate))
    return w0 * (1 + coordinate)


def parameter_prior(w_sigma: np.ndarray, parametrization: str) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of the filter's coordinate of w under the sampling law
    w = (1 + nu) w0, nu ~ N(0, w_sigma) truncated to nu > -1 (plants.sampling), by
    quadrature on a fixed grid (deterministic)."""
    sigma = np.asarray(w_sigma, dtype=float)
    if parametrization == "relative":
        return np.zeros_like(sigma), sigma**2
    means, variances = [], []
    for s in sigma:
        if s == 0:
            means.append(0.0)
            variances.append(0.0)
            continue
        nu = np.linspace(max(-1 + 1e-9, -12 * s), 12 * s, 40001)
        density = np.exp(-0.5 * (nu / s) ** 2)
        density /= density.sum()
        phi = np.log1p(nu)
        mean = float(np.sum(density * phi))
        means.append(mean)
        variances.append(float(np.sum(density * (phi - mean) ** 2)))
    return np.asarray(means), np.asarray(variances)


def _augmented_functions(
    model: PlantModel, dt: float, substeps: int, parametrization: str
) -> tuple[ca.Function, ca.Function]:
    """On z = (x, theta), w from theta (:func:`parameters_from`): ``predict(z, u) -> (z+, dz+/dz)``
    and ``measure(z, u_before) -> (y, dy/dz)``."""
    step = rk4_step_function(model, dt, substeps)
    output = output_function(model)
    z = ca.SX.sym("z", model.n_x + model.n_w)
    u = ca.SX.sym("u", model.n_u)
    x, theta = z[: model.n_x], z[model.n_x :]
    w = parameters_from(theta, ca.DM(np.asarray(model.w_nominal, dtype=float)), parametrization)
    z_next = ca.vertcat(step(x, u, w), theta)
    y = output(x, u, w)
    # Dense outputs: their buffers are plain column-major arrays (see _Evaluator).
    predict = ca.Function("ekf_predict", [z, u], [z_next, ca.densify(ca.jacobian(z_next, z))])
    measure = ca.Function("ekf_measure", [z, u], [ca.densify(y), ca.densify(ca.jacobian(y, z))])
    # Compiled to C (cached on disk): the virtual machine was most of a step's time.
    return compiled_function(predict), compiled_function(measure)


class _Evaluator:
    """A CasADi function of dense inputs and outputs called through its buffer, without
    the DM conversions that cost ten times the evaluation of a small compiled function.

    A column-major (rows, cols) argument or result is a C-ordered numpy (cols, rows)
    array: for a function mapped over a batch B, (n, B) is the batch's (B, n) rows.  The
    results are views of buffers the next call overwrites."""

    def __init__(self, function: ca.Function):
        self.buffer, self.evaluate = function.buffer()
        self.n_in = function.n_in()
        self.results = [np.zeros(function.size_out(i)[::-1]) for i in range(function.n_out())]
        for i, result in enumerate(self.results):
            # CasADi's stubs name a size argument that SWIG takes from the buffer itself.
            self.buffer.set_res(i, memoryview(result))  # type: ignore[call-arg]

    def __call__(self, *arguments: np.ndarray) -> list[np.ndarray]:
        held = [np.ascontiguousarray(a, dtype=float) for a in arguments]  # alive until the call returns
        for i, argument in enumerate(held):
            self.buffer.set_arg(i, memoryview(argument))  # type: ignore[call-arg]
        self.evaluate()
        return self.results


class ExtendedKalmanFilter:
    """An extended Kalman filter of (x, w) from the outputs, on a batch of scenarios.

    The augmented state z = (x, theta), theta the filter's coordinate of w (log(w / w0) by
    default, see :class:`KalmanSettings`), starts at the prior the scenarios are drawn
    from: x at the X0 box's centre with the box's uniform variance (width^2 / 12), theta
    at the sampling law's mean and variance in that coordinate.  Each step
    costs one CasADi call mapped over the batch (the plant's RK4 step and its Jacobian)
    and a few (n_x + n_w)-sized matrix products: microseconds, not an NLP.

    Protocol (the closed loop's): :meth:`update` with y_k, measured under the input
    applied before k (the middle of U at k = 0), then after the input u_k is applied
    :meth:`predict` with it.  Estimates are kept inside the X0 box at k = 0, inside the
    model's validity bounds after, and w inside (0.05, 11) w0.
    """

    def __init__(
        self,
        model: PlantModel,
        settings: KalmanSettings = KalmanSettings(),
        *,
        dt: float | None = None,
        substeps: int | None = None,
    ):
        self.model, self.settings = model, settings
        self.dt = model.dt if dt is None else float(dt)
        self.substeps = model.substeps if substeps is None else int(substeps)
        self._predict, self._measure = _augmented_functions(model, self.dt, self.substeps, settings.parametrization)
        self._mapped: dict[int, tuple[_Evaluator, _Evaluator]] = {}
        self._rollouts: dict[int, _Evaluator] = {}
        n_w = model.n_w
        self.w0 = np.asarray(model.w_nominal, dtype=float)
        lower, upper = np.asarray(model.x0_lower, dtype=float), np.asarray(model.x0_upper, dtype=float)
        theta_mean, theta_variance = parameter_prior(np.asarray(model.w_sigma, dtype=float), settings.parametrization)
        self.z_prior = np.concatenate([0.5 * (lower + upper), theta_mean])
        width = np.maximum(upper - lower, 1e-12)
        self.p_prior = np.diag(np.concatenate([width**2 / 12, theta_variance]))
        self.q = np.diag(np.concatenate([(settings.q_state * width) ** 2, np.full(n_w, settings.q_param**2)]))
        self.r = np.eye(model.n_y) * settings.sigma_y**2
        if settings.parametrization == "log":
            self.z_lower = np.concatenate([model.lower_state_bounds, np.full(n_w, np.log(0.05))])
            self.z_upper = np.concatenate([model.upper_state_bounds, np.full(n_w, np.log(11.0))])
        else:
            self.z_lower = np.concatenate([model.lower_state_bounds, np.full(n_w, -0.95)])
            self.z_upper = np.concatenate([model.upper_state_bounds, np.full(n_w, 10.0)])
        self.u_before = 0.5 * (np.asarray(model.input_lower, dtype=float) + np.asarray(model.input_upper, dtype=float))

    def sensitivity_rollout(self, count: int) -> _Evaluator:
        """``(z_0, S_0, before, after) -> (z_(i+1), S_(i+1), y_i, dy_i/dz_0 = C_i S_i)`` for i < count,
        stacked by columns, with S = dz_i/dz_0 advanced as A_i S_i: the MAP restarts' residuals
        and exact Jacobian in one compiled call (a loop in C over the steps, one per length)."""
        if count not in self._rollouts:
            model = self.model
            step, output = rk4_step_function(model, self.dt, self.substeps), output_function(model)
            n_z = model.n_x + model.n_w
            z, sensitivity = ca.SX.sym("z", n_z), ca.SX.sym("s", n_z, n_z)
            before, u = ca.SX.sym("before", model.n_u), ca.SX.sym("u", model.n_u)
            x, theta = z[: model.n_x], z[model.n_x :]
            w = parameters_from(theta, ca.DM(self.w0), self.settings.parametrization)
            z_next, y = ca.vertcat(step(x, u, w), theta), output(x, before, w)
            one = ca.Function(
                "map_anchor_step",
                [z, sensitivity, before, u],
                [
                    ca.densify(z_next),
                    ca.densify(ca.mtimes(ca.jacobian(z_next, z), sensitivity)),
                    ca.densify(y),
                    ca.densify(ca.mtimes(ca.jacobian(y, z), sensitivity)),
                ],
            )
            rollout = compiled_function(one.mapaccum(f"map_anchor_rollout_{count}", count, 2))
            self._rollouts[count] = _Evaluator(rollout)
        return self._rollouts[count]

    def _functions(self, batch: int) -> tuple[_Evaluator, _Evaluator]:
        if batch not in self._mapped:
            self._mapped[batch] = (_Evaluator(self._predict.map(batch)), _Evaluator(self._measure.map(batch)))
        return self._mapped[batch]

    def start(self, batch: int) -> None:
        """Every scenario of the batch at the prior."""
        self.z = np.tile(self.z_prior, (batch, 1))
        self.p = np.tile(self.p_prior, (batch, 1, 1))
        self.previous_u = np.tile(self.u_before, (batch, 1))
        self.outputs: list[np.ndarray] = []
        self.inputs: list[np.ndarray] = []
        self.anchor = MapAnchor(self) if self.settings.anchor_steps else None
        self.anchor_guesses: list[np.ndarray | None] = [None] * batch

    def update(self, y: np.ndarray) -> None:
        """Correct with y_k (B, n_y), measured under the last input given to :meth:`predict`;
        at an anchor step, restart from the maximum a posteriori estimate of every output so far."""
        y = np.asarray(y, dtype=float).reshape(self.z.shape[0], self.model.n_y)
        self._correct(y)
        self.outputs.append(y.copy())
        if self.anchor is not None and len(self.outputs) - 1 in self.settings.anchor_steps:
            self.anchor.restart(np.stack(self.outputs, axis=1), np.stack(self.inputs, axis=1))

    def _correct(self, y: np.ndarray) -> None:
        batch, n_z, n_y = self.z.shape[0], self.z.shape[1], self.model.n_y
        _, measure = self._functions(batch)
        predicted, jac = measure(self.z, self.previous_u)  # (B, n_y), (B n_z, n_y)
        h = jac.reshape(batch, n_z, n_y).transpose(0, 2, 1)  # (B, n_y, n_z)
        ph = self.p @ h.transpose(0, 2, 1)  # (B, n_z, n_y)
        s = h @ ph + self.r
        gain = np.linalg.solve(s, ph.transpose(0, 2, 1)).transpose(0, 2, 1)  # P H' S^-1
        innovation = np.asarray(y, dtype=float).reshape(batch, n_y) - predicted
        # Joseph form: stays symmetric positive definite in floating point.
        i_kh = np.eye(n_z) - gain @ h
        p_new = i_kh @ self.p @ i_kh.transpose(0, 2, 1) + gain @ self.r @ gain.transpose(0, 2, 1)
        self._accept(self.z + (gain @ innovation[:, :, None])[:, :, 0], p_new)

    def predict(self, u: np.ndarray) -> None:
        """Advance the estimate under the input u_k (B, n_u) just applied."""
        batch, n_z = self.z.shape
        predict, _ = self._functions(batch)
        u = np.asarray(u, dtype=float).reshape(batch, self.model.n_u)
        z_next, jac = predict(self.z, u)  # (B, n_z), (B n_z, n_z)
        a = jac.reshape(batch, n_z, n_z).transpose(0, 2, 1)
        self._accept(z_next.copy(), a @ self.p @ a.transpose(0, 2, 1) + self.q)
        self.previous_u = u
        self.inputs.append(u.copy())

    def _accept(self, z: np.ndarray, p: np.ndarray) -> None:
        """Take the new estimate where it is finite (a scenario whose step overflowed
        keeps its previous one rather than poisoning every later step), clipped to the
        bounds, with P symmetrized."""
        finite = np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(p), axis=(1, 2))
        self.z = np.where(
            finite[:, None], np.clip(np.where(finite[:, None], z, 0.0), self.z_lower, self.z_upper), self.z
        )
        self.p = np.where(finite[:, None, None], 0.5 * (p + p.transpose(0, 2, 1)), self.p)

    @property
    def x(self) -> np.ndarray:
        return self.z[:, : self.model.n_x]

    @property
    def w(self) -> np.ndarray:
        return parameters_from(self.z[:, self.model.n_x :], self.w0, self.settings.parametrization)

    def run(self, y: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Filter whole records: y (B, N+1, n_y) measured the closed loop's way, u (B, N, n_u).
        Returns the estimates after each y_k: x (B, N+1, n_x) and w (B, N+1, n_w)."""
        batch, count = y.shape[0], y.shape[1]
        self.start(batch)
        xs = np.empty((batch, count, self.model.n_x))
        ws = np.empty((batch, count, self.model.n_w))
        for k in range(count):
            self.update(y[:, k])
            xs[:, k], ws[:, k] = self.x, self.w
            if k < u.shape[1]:
                self.predict(u[:, k])
        return xs, ws


class UnscentedKalmanFilter(ExtendedKalmanFilter):
    """The same filter with the unscented transform instead of linearization: 2 n + 1
    sigma points of z (n = n_x + n_w; weights 1 / 2n, none on the mean: alpha = 1,
    kappa = 0), each advanced by the plant's step, one mapped CasADi call for the batch.
    Sigma points are clipped to the bounds before they are propagated."""

    def __init__(
        self,
        model: PlantModel,
        settings: KalmanSettings = KalmanSettings(),
        *,
        dt: float | None = None,
        substeps: int | None = None,
    ):
        super().__init__(model, settings, dt=dt, substeps=substeps)
        step, output = rk4_step_function(model, self.dt, self.substeps), output_function(model)
        z = ca.SX.sym("z", model.n_x + model.n_w)
        u = ca.SX.sym("u", model.n_u)
        x, theta = z[: model.n_x], z[model.n_x :]
        w = parameters_from(theta, ca.DM(self.w0), settings.parametrization)
        self._advance = ca.Function("ukf_advance", [z, u], [ca.vertcat(step(x, u, w), theta)])
        self._observe = ca.Function("ukf_observe", [z, u], [output(x, u, w)])
        self._sigma_maps: dict[int, tuple[ca.Function, ca.Function]] = {}

    def _sigma_functions(self, count: int) -> tuple[ca.Function, ca.Function]:
        if count not in self._sigma_maps:
            self._sigma_maps[count] = (self._advance.map(count), self._observe.map(count))
        return self._sigma_maps[count]

    def _sigma_points(self) -> np.ndarray:
        """(B, 2n, n): z +- sqrt(n) columns of chol(P)."""
        batch, n = self.z.shape
        jitter = 1e-12 * np.eye(n)
        try:
            root = np.linalg.cholesky(self.p + jitter)
        except np.linalg.LinAlgError:
            values, vectors = np.linalg.eigh(self.p)
            root = vectors * np.sqrt(np.clip(values, 0, None))[:, None, :]
        spread = np.sqrt(n) * root.transpose(0, 2, 1)  # rows: the columns of the root
        points = np.concatenate([self.z[:, None] + spread, self.z[:, None] - spread], axis=1)
        return np.clip(points, self.z_lower, self.z_upper)

    def _through(self, function_index: int, points: np.ndarray, u: np.ndarray) -> np.ndarray:
        batch, count, n = points.shape
        function = self._sigma_functions(batch * count)[function_index]
        inputs = np.repeat(u, count, axis=0)
        out = np.asarray(function(points.reshape(batch * count, n).T, inputs.T)).T
        return out.reshape(batch, count, -1)

    def _correct(self, y: np.ndarray) -> None:
        batch, n = self.z.shape
        points = self._sigma_points()
        outputs = self._through(1, points, self.previous_u)  # (B, 2n, n_y)
        y_mean = outputs.mean(axis=1)
        dy, dz = outputs - y_mean[:, None], points - points.mean(axis=1, keepdims=True)
        s = np.einsum("bci,bcj->bij", dy, dy) / (2 * n) + self.r
        cross = np.einsum("bci,bcj->bij", dz, dy) / (2 * n)
        gain = np.linalg.solve(s, cross.transpose(0, 2, 1)).transpose(0, 2, 1)
        innovation = np.asarray(y, dtype=float).reshape(batch, -1) - y_mean
        z_new = self.z + (gain @ innovation[:, :, None])[:, :, 0]
        self._accept(z_new, self.p - gain @ s @ gain.transpose(0, 2, 1))

    def predict(self, u: np.ndarray) -> None:
        batch, n = self.z.shape
        u = np.asarray(u, dtype=float).reshape(batch, self.model.n_u)
        advanced = self._through(0, self._sigma_points(), u)  # (B, 2n, n)
        mean = advanced.mean(axis=1)
        d = advanced - mean[:, None]
        self._accept(mean, np.einsum("bci,bcj->bij", d, d) / (2 * n) + self.q)
        self.previous_u = u
        self.inputs.append(u.copy())


class MapAnchor:
    """The maximum a posteriori (x_0, w) of each scenario from every output so far, the
    filter's restart point at its anchor steps.

    The plant is deterministic given (x_0, w) and the inputs, so the estimate at step k
    solves, in the filter's coordinates z_0 = (x_0, phi),

        min  sum_{i<=k} ||(y_i - h(z_i, u_(i-1))) / anchor_sigma_y||^2 + ||(phi - m) / s||^2
             + rho ||(x_0 - c) / width||^2,   z_(i+1) = f(z_i, u_i),  x_0 in the X0 box,

    (m, s: the sampling law's moments of phi; rho = 1e-6 only decides what the outputs leave
    flat), the full-information problem the CE NMPC's estimator solves, by SciPy's bounded
    trust-region least squares with the exact Jacobian: the outputs' sensitivities to z_0
    propagated along the trajectory (dz_(i+1)/dz_0 = A_i dz_i/dz_0), one compiled call per
    residual (:meth:`ExtendedKalmanFilter.sensitivity_rollout`), so a solve at step k is
    milliseconds, where the IPOPT estimator's masked horizon-long NLP costs a third of a second.

    The filter then restarts at z_k of the solution, with the posterior covariance
    propagated to k (``anchor_covariance="posterior"``) or its own (``"filter"``).  A
    scenario whose solve fails keeps the filter's estimate."""

    PULL = 1e-6

    def __init__(self, kalman: ExtendedKalmanFilter):
        self.kalman = kalman
        model, n_x = kalman.model, kalman.model.n_x
        theta_mean, theta_variance = parameter_prior(
            np.asarray(model.w_sigma, dtype=float), kalman.settings.parametrization
        )
        lower, upper = np.asarray(model.x0_lower, dtype=float), np.asarray(model.x0_upper, dtype=float)
        self.centre, self.width = 0.5 * (lower + upper), upper - lower
        self.theta_mean, self.theta_std = theta_mean, np.sqrt(theta_variance)
        # Unknowns with no spread (a point X0 range, a certain parameter) stay at their value.
        self.free = np.concatenate([self.width > 0, self.theta_std > 0])
        self.lower = np.concatenate([lower, kalman.z_lower[n_x:]])[self.free]
        self.upper = np.concatenate([upper, kalman.z_upper[n_x:]])[self.free]
        for k in kalman.settings.anchor_steps:  # built (compiled, or loaded from the cache) before the loop runs
            kalman.sensitivity_rollout(k + 1)

    def trajectory(self, z0: np.ndarray, y: np.ndarray, u: np.ndarray):
        """Weighted output residuals (k+1, n_y), their Jacobian in z_0 (k+1, n_y, n_z), z_k and dz_k/dz_0,
        for k >= 1 (anchor steps are)."""
        kalman, n_z, count = self.kalman, z0.size, y.shape[0]
        sigma = kalman.settings.anchor_sigma_y
        before = np.concatenate([kalman.u_before[None], u])  # y_i is measured under u_(i-1)
        after = np.concatenate([u, u[-1:]])  # the last one is unused
        # Buffers in _Evaluator's layout: row i of a result is column i of the CasADi matrix.
        states, sensitivities, outputs, output_sensitivities = kalman.sensitivity_rollout(count)(
            z0, np.eye(n_z), before, after
        )
        residuals = (y - outputs) / sigma
        jacobian = -output_sensitivities.reshape(count, n_z, -1).transpose(0, 2, 1) / sigma
        last = count - 2  # z_(i+1) is the i-th
        return residuals, jacobian, states[last].copy(), sensitivities[last * n_z : (last + 1) * n_z].T.copy()

    def problem(self, y: np.ndarray, u: np.ndarray):
        """The MAP problem on y (k+1, n_y), u (k, n_u) in the free coordinates v of z_0:
        ``(evaluate, z_of)``, ``evaluate(v) -> (residuals, Jacobian)`` (the weighted outputs'
        and the prior's; the objective is half their squared norm) and ``z_of(v) -> z_0``."""
        n_x, free = self.kalman.model.n_x, self.free
        z_fixed = np.concatenate([self.centre, self.theta_mean])
        spread = np.concatenate([self.width, self.theta_std])[free]
        weights = np.concatenate([np.full(n_x, np.sqrt(self.PULL)), np.ones(free.size - n_x)])[free] / spread
        cache: dict = {}

        def z_of(v):
            z0 = z_fixed.copy()
            z0[free] = v
            return z0

        def evaluate(v):
            key = v.tobytes()
            if key not in cache:
                residuals, jacobian, _, _ = self.trajectory(z_of(v), y, u)
                prior = weights * (v - z_fixed[free])
                cache.clear()
                cache[key] = (
                    np.nan_to_num(np.concatenate([residuals.ravel(), prior]), nan=1e6, posinf=1e6, neginf=-1e6),
                    np.nan_to_num(np.concatenate([jacobian.reshape(-1, free.size)[:, free], np.diag(weights)])),
                )
            return cache[key]

        return evaluate, z_of

    def cost(self, z0: np.ndarray, y: np.ndarray, u: np.ndarray) -> float:
        """The MAP objective (half the squared residuals) at z_0 (the box and bounds not checked)."""
        evaluate, _ = self.problem(y, u)
        return 0.5 * float(np.sum(evaluate(np.asarray(z0, dtype=float)[self.free])[0] ** 2))

    def fit(self, y: np.ndarray, u: np.ndarray, guess: np.ndarray, evaluations: int | None = None):
        """SciPy's trust-region solve of the MAP problem from ``guess`` (clipped to the bounds)
        in at most ``evaluations`` residual evaluations (the settings' by default): (z_0,
        SciPy's result, whose ``cost`` is the objective, half the squared residuals)."""
        evaluate, z_of = self.problem(y, u)
        result = least_squares(
            lambda v: evaluate(v)[0],
            np.clip(guess[self.free], self.lower, self.upper),
            jac=lambda v: evaluate(v)[1],
            bounds=(self.lower, self.upper),
            method="trf",
            x_scale="jac",
            max_nfev=self.kalman.settings.anchor_evaluations if evaluations is None else evaluations,
        )
        return z_of(result.x), result

    def solve(self, y: np.ndarray, u: np.ndarray, guess: np.ndarray):
        """(z_0, z_k, covariance of z_k) for one scenario, or None where the solve failed."""
        free = self.free
        z0, result = self.fit(y, u, guess)
        if result.status < 0 or not np.all(np.isfinite(result.x)):
            return None
        _, _, z_k, sensitivity = self.trajectory(z0, y, u)
        if not np.all(np.isfinite(z_k)):
            return None
        information = result.jac.T @ result.jac
        covariance0 = np.zeros((z0.size, z0.size))
        covariance0[np.ix_(free, free)] = np.linalg.pinv(information)
        return z0, z_k, sensitivity @ covariance0 @ sensitivity.T

    def restart(self, y: np.ndarray, u: np.ndarray) -> None:
        """Solve every scenario of the batch on y (B, k+1, n_y), u (B, k, n_u); restart the filter."""
        kalman = self.kalman
        z, p = kalman.z.copy(), kalman.p.copy()
        for j in range(y.shape[0]):
            guess = kalman.anchor_guesses[j]
            solved = self.solve(y[j], u[j], kalman.z_prior if guess is None else guess)
            if solved is None:
                continue
            kalman.anchor_guesses[j], z[j] = solved[0], solved[1]
            if kalman.settings.anchor_covariance == "posterior":
                p[j] = solved[2] + kalman.q
        kalman._accept(z, p)


def kalman_filter(model: PlantModel, settings: KalmanSettings = KalmanSettings(), **timing) -> ExtendedKalmanFilter:
    """The filter ``settings.kind`` names."""
    cls = UnscentedKalmanFilter if settings.kind == "ukf" else ExtendedKalmanFilter
    return cls(model, settings, **timing)
