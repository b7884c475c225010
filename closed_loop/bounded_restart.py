"""The deployable filter with a bounded cost per step, written as CasADi functions so that the
same arithmetic runs in Python and as generated C (:mod:`learning.native`).

The deployable controller's estimator (:class:`~closed_loop.estimation.MapAnchor`) restarts the
EKF at its anchor steps from the maximum a posteriori (x_0, w) of every output so far, solved
by SciPy's trust-region least squares in up to ``anchor_evaluations`` residual evaluations inside
one control step: milliseconds at k = 160, and no C.  Here the same MAP problem (same residuals,
same prior, same bounds) is solved by Levenberg-Marquardt (Nielsen's damping update, bounds
held where active) with a fixed number of residual evaluations per restart, **spread over
control steps at a bounded cost per step**: at an anchor step a the
outputs y_0..y_a are frozen and each control step from a on makes at most ``budget`` calls of
the rollout's chunk (``chunk`` steps with their sensitivities), whatever a: an evaluation's
rollout of y_0..y_a stops where the budget runs out and resumes at the next step, and at its
end the Levenberg-Marquardt update accepts or rejects it and proposes the next iterate.  The
restart's correction needs the best iterate rolled out to the restart step k; the rollout of
the best iterate to a is kept (the candidate's, when the update accepts it), and from the step
after the evaluations it is resumed from a over the steps since, at most ``budget`` chunks a
step, gaining on the one new step each step brings; at the first step k it reaches, the filter
restarts from it, corrected by one Gauss-Newton step on the outputs y_0..y_(k-1) (linearized
through the sensitivity S_k), with its posterior covariance, before it corrects with y_k.  The
arithmetic is that of one rollout of the best iterate to k (a masked step leaves the rollout's
state as it is, so the split changes no bit); only the schedule is new
(:meth:`BoundedRestart.restart_step`, :meth:`BoundedRestart.chunks_at`).

Every number of a step comes out of one of the functions of :func:`restart_functions` (the EKF's
predict and correct, the features, a chunk of the rollout, the Levenberg-Marquardt update, the
restart); the code around them only copies, compares with 0 and tests finiteness, which Python
and C do alike, so :class:`BoundedRestartFilter` and the generated C library give the same bits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from closed_loop.estimation import ExtendedKalmanFilter, KalmanSettings, MapAnchor, parameters_from
from optimal_control.compiled import compiled_function
from plants.discretization import output_function, rk4_step_function
from plants.model import PlantModel


@dataclass(frozen=True)
class BoundedRestart:
    """``evaluations``: residual evaluations per restart (>= 2: the start and one step), one
    count for all, or one per restart in the anchors' order, the last repeated (the first
    restart starts from the prior, far from the MAP, and its rollouts are the shortest; the
    later ones start from the last restart's solution);
    ``chunk``: steps per call of the rollout (a loop in C inside one call); ``budget``: rollout
    chunks per control step, the bound on a step's cost whatever the anchor (an evaluation's
    rollout resumes at the next step where the budget ran out).  The defaults were chosen on the
    reactor's selection cloud (docs/deployable.md): 12 evaluations for the first restart, from the
    prior, 8 for the later ones, at 2 chunks of 10 steps per step, where more than half of the
    reactor's steps carry 2 chunks (worst step about 2x the median, ~0.15 ms of loaded CPU);
    :func:`fitted_schedule` keeps, of a design's restarts, those this budget ends in time (the
    deployable's 15, 20, 30, 40, 60, 80, 160 become 15, 30, 60, 160 on the reactor);
    ``damping``: Levenberg-Marquardt's first damping (of the Hessian's diagonal, Marquardt's
    scaling), then Nielsen's update: times max(1/3, 1 - (2 rho - 1)^3) on an accepted step of
    gain ratio rho, times nu on a rejected one, nu doubling per rejection in a row (within 1e-9 ..
    1e9); an unknown on a bound that the gradient pushes out of stays there for the step."""

    evaluations: int | tuple[int, ...] = (12, 8)
    chunk: int = 10
    budget: int = 2
    damping: float = 1e-2

    def __post_init__(self) -> None:
        counts = self.evaluations if isinstance(self.evaluations, (tuple, list)) else (self.evaluations,)
        if not counts:
            raise ValueError("evaluations: must be an integer >= 2 or a non-empty tuple of them, got ()")
        for name, values, least in (
            ("evaluations", counts, 2),
            ("chunk", (self.chunk,), 1),
            ("budget", (self.budget,), 1),
        ):
            for value in values:
                if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
                    raise ValueError(f"{name}: must be an integer >= {least}, got {value!r}")
        counts = tuple(int(v) for v in counts)
        object.__setattr__(self, "evaluations", counts[0] if len(counts) == 1 else counts)
        if not (np.isfinite(self.damping) and self.damping > 0):
            raise ValueError(f"damping: must be finite and > 0, got {self.damping!r}")

    def describe(self) -> dict:
        return {
            "evaluations": self.evaluations if isinstance(self.evaluations, int) else list(self.evaluations),
            "chunk": int(self.chunk),
            "budget": int(self.budget),
            "damping": float(self.damping),
        }

    def counts(self, restarts: int) -> tuple[int, ...]:
        """The evaluations of each of ``restarts`` restarts."""
        counts = (self.evaluations,) if isinstance(self.evaluations, int) else self.evaluations
        return tuple(counts[min(i, len(counts) - 1)] for i in range(restarts))

    def count(self, order: int) -> int:
        """The evaluations of the restart ``order`` (0: the first)."""
        return self.counts(order + 1)[-1]

    # The schedule, in integer arithmetic as in C (learning/native.py's template).
    def evaluation_chunks(self, anchor: int) -> int:
        """Chunk calls of one evaluation: the rollout of the outputs y_0..y_anchor."""
        return (anchor + 1 + self.chunk - 1) // self.chunk

    def evaluation_steps(self, anchor: int, order: int = 0) -> int:
        """Control steps of the evaluations, from the anchor on, ``budget`` chunk calls each."""
        return (self.count(order) * self.evaluation_chunks(anchor) + self.budget - 1) // self.budget

    def restart_step(self, anchor: int, order: int = 0) -> int | None:
        """The step at which the restart at ``anchor`` replaces the filter's estimate: the first
        at which the correction's rollout, which starts the step after the evaluations and gains
        up to budget * chunk steps per step on the one new step, has reached it (None: never, at
        budget * chunk = 1)."""
        first = anchor + self.evaluation_steps(anchor, order)
        behind, reach = first - anchor, self.budget * self.chunk
        if behind <= reach:
            return first
        if reach < 2:
            return None
        return first + (behind - reach + reach - 2) // (reach - 1)  # ceil((behind - reach) / (reach - 1))

    def chunks_at(self, anchor: int, step: int, order: int = 0) -> int:
        """Chunk calls the restart at ``anchor`` makes at control ``step`` (at most ``budget``)."""
        first, end = anchor + self.evaluation_steps(anchor, order), self.restart_step(anchor, order)
        if anchor <= step < first:
            total = self.count(order) * self.evaluation_chunks(anchor)
            return min(self.budget, total - (step - anchor) * self.budget)
        if step < first or (end is not None and step > end):
            return 0
        behind = first - anchor - (step - first) * (self.budget * self.chunk - 1)
        return min(self.budget, (behind + self.chunk - 1) // self.chunk)


def check_schedule(kalman: KalmanSettings, restart: BoundedRestart, horizon: int) -> None:
    """Each restart that starts within the horizon must end before the next anchor and by
    the last step (anchors at or past the horizon never start, as with MapAnchor)."""
    if kalman.kind != "ekf":
        raise ValueError(f"kind: the bounded restart runs on the EKF only, got {kalman.kind!r}")
    steps = [a for a in kalman.anchor_steps if a < horizon]
    for index, start in enumerate(steps):
        following = steps[index + 1] if index + 1 < len(steps) else horizon
        last, before = following - 1, "next anchor" if following < horizon else "last step"
        end = restart.restart_step(start, index)  # the anchors are sorted: index is the restart's order
        if end is None or end > last:
            least = _least_budget(restart, start, last, index)
            allowed = f"budget >= {least}" if least is not None else "no budget"
            ends = "never end" if end is None else f"end at step {end}"
            raise ValueError(
                f"budget: the restart at step {start} must end by step {last}, before the {before}, and "
                f"{restart.count(index)} evaluations of {restart.evaluation_chunks(start)} chunks at "
                f"{restart.budget} chunks per step {ends}; {allowed} ends it in time"
            )


def fitted_schedule(kalman: KalmanSettings, restart: BoundedRestart, horizon: int) -> KalmanSettings:
    """``kalman`` with only the restarts that ``restart`` ends in time within ``horizon``: in
    order, an anchor that comes while the last kept restart still runs, or whose own restart
    would not end by the last step, is skipped, so the budget, the bound on a step's cost, is
    kept whatever the design's anchors (a budget raised to fit them all would make every
    restart step dearer: 6 chunks for the deployable's anchors on the reactor)."""
    kept: list[int] = []
    end = -1
    for anchor in (a for a in kalman.anchor_steps if a < horizon):
        if anchor <= end:
            continue
        finish = restart.restart_step(anchor, len(kept))
        if finish is None or finish > horizon - 1:
            continue
        kept.append(anchor)
        end = finish
    fitted = replace(kalman, anchor_steps=tuple(kept))
    check_schedule(fitted, restart, horizon)
    return fitted


def _least_budget(restart: BoundedRestart, anchor: int, last: int, order: int) -> int | None:
    """The smallest budget whose restart at ``anchor`` ends by ``last`` (None: none does)."""
    most = restart.count(order) * restart.evaluation_chunks(anchor)  # one step of evaluations
    for budget in range(restart.budget, most + 1):
        end = replace(restart, budget=budget).restart_step(anchor, order)
        if end is not None and end <= last:
            return budget
    return None


@dataclass(frozen=True)
class RestartConstants:
    """The numbers the functions close over, which the C library holds as data too."""

    z_prior: np.ndarray
    p_prior: np.ndarray
    u_before: np.ndarray  # the input before t = 0: the middle of U
    map_fixed: np.ndarray  # the MAP's prior mean (where the unknowns without spread stay)
    map_lower: np.ndarray  # the MAP's bounds, equal to map_fixed where there is no spread
    map_upper: np.ndarray
    map_weights: np.ndarray  # the prior residuals' weights, MapAnchor's (0 where there is no spread)


def restart_constants(model: PlantModel, kalman: KalmanSettings) -> RestartConstants:
    ekf = _plain_filter(model, kalman)
    anchor = MapAnchor(ekf)  # its bounds and prior (no anchor steps: nothing compiled)
    fixed = np.concatenate([anchor.centre, anchor.theta_mean])
    lower, upper = fixed.copy(), fixed.copy()
    lower[anchor.free], upper[anchor.free] = anchor.lower, anchor.upper
    spread = np.concatenate([anchor.width, anchor.theta_std])
    pull = np.concatenate([np.full(model.n_x, math.sqrt(MapAnchor.PULL)), np.ones(model.n_w)])
    weights = np.zeros(fixed.size)
    weights[anchor.free] = pull[anchor.free] / spread[anchor.free]
    return RestartConstants(ekf.z_prior, ekf.p_prior, ekf.u_before, fixed, lower, upper, weights)


def _plain_filter(model: PlantModel, kalman: KalmanSettings) -> ExtendedKalmanFilter:
    """The EKF of ``kalman`` without its restarts: its constants, Q, R and bounds."""
    return ExtendedKalmanFilter(model, KalmanSettings(**{**kalman.describe(), "anchor_steps": ()}))


def _clip(value, lower, upper):
    return ca.fmin(ca.fmax(value, ca.DM(lower)), ca.DM(upper))


def _symmetric(p):
    return 0.5 * (p + p.T)


def _ekf_functions(model: PlantModel, kalman: KalmanSettings, ekf: ExtendedKalmanFilter) -> list[ca.Function]:
    step, output = rk4_step_function(model, ekf.dt, ekf.substeps), output_function(model)
    n_z = model.n_x + model.n_w
    z, p = ca.SX.sym("z", n_z), ca.SX.sym("p", n_z, n_z)
    u, y = ca.SX.sym("u", model.n_u), ca.SX.sym("y", model.n_y)
    x, theta = z[: model.n_x], z[model.n_x :]
    w = parameters_from(theta, ca.DM(ekf.w0), kalman.parametrization)
    z_next = ca.vertcat(step(x, u, w), theta)
    a = ca.jacobian(z_next, z)
    p_next = a @ p @ a.T + ca.DM(ekf.q)
    predict = ca.Function(
        "nat_ekf_predict",
        [z, p, u],
        [_clip(z_next, ekf.z_lower, ekf.z_upper), _symmetric(p_next), ca.sum1(z_next) + ca.sum1(ca.sum2(p_next))],
    )
    predicted = output(x, u, w)
    h = ca.jacobian(predicted, z)
    ph = p @ h.T
    gain = ca.solve(h @ ph + ca.DM(ekf.r), ph.T).T
    i_kh = ca.DM.eye(n_z) - gain @ h
    z_new = z + gain @ (y - predicted)
    p_new = i_kh @ p @ i_kh.T + gain @ ca.DM(ekf.r) @ gain.T  # Joseph form, as the EKF's
    correct = ca.Function(
        "nat_ekf_correct",
        [z, p, u, y],
        [_clip(z_new, ekf.z_lower, ekf.z_upper), _symmetric(p_new), ca.sum1(z_new) + ca.sum1(ca.sum2(p_new))],
    )
    k = ca.SX.sym("k")
    features = ca.Function("nat_features", [z, k], [ca.vertcat(x, w / ca.DM(ekf.w0) - 1, k)])
    return [predict, correct, features]


def _chunk_function(model: PlantModel, kalman: KalmanSettings, ekf: ExtendedKalmanFilter, chunk: int) -> ca.Function:
    """``(z_i, S_i, cost, g, H, y, before, after, masks) -> the same after `chunk` steps``: the
    weighted residuals' squared norm, J'r and J'J accumulated where masks[0] is 1 (J the
    residuals' Jacobian in z_0, S = dz_i/dz_0), z and S advanced where masks[1] is 1."""
    step, output = rk4_step_function(model, ekf.dt, ekf.substeps), output_function(model)
    n_z, sigma = model.n_x + model.n_w, kalman.anchor_sigma_y
    z, s = ca.SX.sym("z", n_z), ca.SX.sym("s", n_z, n_z)
    cost, g, hessian = ca.SX.sym("c"), ca.SX.sym("g", n_z), ca.SX.sym("h", n_z, n_z)
    y, before, after = ca.SX.sym("y", model.n_y), ca.SX.sym("b", model.n_u), ca.SX.sym("a", model.n_u)
    masks = ca.SX.sym("m", 2)
    x, theta = z[: model.n_x], z[model.n_x :]
    w = parameters_from(theta, ca.DM(ekf.w0), kalman.parametrization)
    predicted = output(x, before, w)
    residual = (y - predicted) / sigma
    jacobian = -(ca.jacobian(predicted, z) @ s) / sigma
    z_next = ca.vertcat(step(x, after, w), theta)
    s_next = ca.jacobian(z_next, z) @ s
    # if_else, not a product: a masked step's NaN (a held input past the data) must not leak.
    one = ca.Function(
        "nat_map_step",
        [z, s, cost, g, hessian, y, before, after, masks],
        [
            ca.if_else(masks[1], z_next, z),
            ca.if_else(masks[1], s_next, s),
            ca.if_else(masks[0], cost + ca.sumsqr(residual), cost),
            ca.if_else(masks[0], g + jacobian.T @ residual, g),
            ca.if_else(masks[0], hessian + jacobian.T @ jacobian, hessian),
        ],
    )
    roll = one.mapaccum("nat_map_roll", chunk, 5)
    args = [ca.MX.sym(name, *one.size_in(i)) for i, name in enumerate(one.name_in())]
    mapped = [ca.MX.sym(f"{name}s", one.size_in(i + 5)[0], chunk) for i, name in enumerate(one.name_in()[5:])]
    out = roll(*args[:5], *mapped)
    last = [o[:, -one.size_out(i)[1] :] for i, o in enumerate(out)]
    return ca.Function("nat_map_chunk", [*args[:5], *mapped], last)


def _map_functions(model: PlantModel, ekf: ExtendedKalmanFilter, constants: RestartConstants) -> list[ca.Function]:
    n_z = model.n_x + model.n_w
    free, weights = constants.map_lower < constants.map_upper, constants.map_weights
    mask = ca.DM(free.astype(float))

    def projected(hessian):
        return ca.diag(mask) @ hessian @ ca.diag(mask) + ca.diag(1 - mask)

    guess = ca.SX.sym("guess", n_z)
    start = ca.Function("nat_map_start", [guess], [_clip(guess, constants.map_lower, constants.map_upper)])
    best = [ca.SX.sym("zb", n_z), ca.SX.sym("cb"), ca.SX.sym("gb", n_z), ca.SX.sym("hb", n_z, n_z)]
    candidate = [ca.SX.sym("zc", n_z), ca.SX.sym("cc"), ca.SX.sym("gc", n_z), ca.SX.sym("hc", n_z, n_z)]
    damping, nu, predicted, have = ca.SX.sym("damping"), ca.SX.sym("nu"), ca.SX.sym("pred"), ca.SX.sym("have")
    distance = candidate[0] - ca.DM(constants.map_fixed)
    with_prior = [
        candidate[0],
        candidate[1] + ca.sumsqr(ca.DM(weights) * distance),
        candidate[2] + ca.DM(weights**2) * distance,
        candidate[3] + ca.diag(ca.DM(weights**2)),
    ]
    accept = ca.logic_or(have == 0, with_prior[1] < best[1])
    kept = [ca.if_else(accept, new, old) for new, old in zip(with_prior, best, strict=True)]
    # Nielsen's update: the damping follows the gain ratio of the actual to the predicted decrease
    # (at most 1: the factor is then its least, 1/3), and grows by nu, doubled, per rejection.
    ratio = ca.fmin(ca.if_else(predicted > 0, (best[1] - with_prior[1]) / predicted, 0), 1)
    shrunk = ca.if_else(have == 0, damping, ca.fmax(damping * ca.fmax(1.0 / 3, 1 - (2 * ratio - 1) ** 3), 1e-9))
    damping_next = ca.if_else(accept, shrunk, ca.fmin(damping * nu, 1e9))
    nu_next = ca.if_else(accept, 2, ca.fmin(2 * nu, 1e9))
    z, gradient = kept[0], kept[2]
    # A bound is active where the iterate is on it and the gradient pushes out: that unknown stays.
    active = ca.logic_or(
        ca.logic_and(z <= ca.DM(constants.map_lower), gradient > 0),
        ca.logic_and(z >= ca.DM(constants.map_upper), gradient < 0),
    )
    moving = mask * (1 - active)
    hessian = ca.diag(moving) @ kept[3] @ ca.diag(moving) + ca.diag(1 - moving)
    step = ca.solve(hessian + damping_next * ca.diag(ca.diag(hessian)), -(moving * gradient))
    proposal = _clip(z + step, constants.map_lower, constants.map_upper)
    taken = proposal - z  # the clipped step, whose decrease the model predicts
    predicted_next = -(2 * ca.dot(gradient, taken) + ca.bilin(kept[3], taken, taken))
    # `accepted` tells the caller to keep the candidate's rollout too: the correction resumes it.
    update = ca.Function(
        "nat_map_update",
        [*best, damping, nu, predicted, *candidate, have],
        [*kept, damping_next, nu_next, proposal, predicted_next, accept],
    )
    z_k, s_k, z_0 = ca.SX.sym("zk", n_z), ca.SX.sym("sk", n_z, n_z), ca.SX.sym("z0", n_z)
    gradient, information = ca.SX.sym("g", n_z), ca.SX.sym("info", n_z, n_z)
    # One Gauss-Newton step on every output before k (those since the anchor too), linearized
    # through S_k = dz_k/dz_0 of the best iterate's rollout, resumed from the anchor to k.
    hessian = projected(information + ca.diag(ca.DM(weights**2)))
    total_gradient = mask * (gradient + ca.DM(weights**2) * (z_0 - ca.DM(constants.map_fixed)))
    covariance0 = ca.diag(mask) @ ca.solve(hessian, ca.DM.eye(n_z)) @ ca.diag(mask)
    z_new = z_k - s_k @ (covariance0 @ total_gradient)
    p_k = s_k @ covariance0 @ s_k.T + ca.DM(ekf.q)
    restart = ca.Function(
        "nat_map_restart",
        [z_k, s_k, z_0, gradient, information],
        [_clip(z_new, ekf.z_lower, ekf.z_upper), _symmetric(p_k), ca.sum1(z_new) + ca.sum1(ca.sum2(p_k))],
    )
    return [start, update, restart]


def restart_functions(
    model: PlantModel, kalman: KalmanSettings, restart: BoundedRestart
) -> tuple[dict[str, ca.Function], RestartConstants]:
    """The step's functions by name (``nat_ekf_predict``, ``nat_ekf_correct``, ``nat_features``,
    ``nat_map_chunk``, ``nat_map_start``, ``nat_map_update``, ``nat_map_restart``) and the
    constants; see :class:`BoundedRestartFilter` for how a step calls them."""
    ekf = _plain_filter(model, kalman)
    constants = restart_constants(model, kalman)
    functions = [
        *_ekf_functions(model, kalman, ekf),
        _chunk_function(model, kalman, ekf, restart.chunk),
        *_map_functions(model, ekf, constants),
    ]
    return {f.name(): f for f in functions}, constants


class BoundedRestartFilter:
    """The filter of one scenario, step by step: :meth:`step` takes y_k and the input applied
    at k - 1 (None at k = 0) and returns the policy's features (x_k, w / w0 - 1, k) of the
    estimate.  Between restarts it is the EKF; see the module for the restarts.  Each number
    comes from a function of :func:`restart_functions` (compiled, like the EKF's, unless
    ``compile`` is False), so :mod:`learning.native`'s C library repeats it bit for bit."""

    def __init__(
        self,
        model: PlantModel,
        kalman: KalmanSettings,
        restart: BoundedRestart | None = None,
        *,
        horizon: int | None = None,
        compile: bool = True,
    ):
        self.model = model
        self.horizon = model.horizon if horizon is None else int(horizon)
        if restart is None:  # the default schedule, with the design's restarts it ends in time
            self.restart = BoundedRestart()
            self.kalman = fitted_schedule(kalman, self.restart, self.horizon)
        else:
            self.restart, self.kalman = restart, kalman
        check_schedule(self.kalman, self.restart, self.horizon)
        functions, self.constants = restart_functions(model, self.kalman, self.restart)
        self.functions = {name: compiled_function(f) if compile else f for name, f in functions.items()}
        self.reset()

    def reset(self) -> None:
        """Back to the prior: the next :meth:`step` is k = 0."""
        model, size = self.model, self.horizon + 1 + self.restart.chunk
        self.k = 0
        self.z, self.p = self.constants.z_prior.copy(), self.constants.p_prior.copy()
        # Row i: y_i, u_i and u_(i-1), the input y_i is measured under (the middle of U at i = 0).
        self.outputs, self.inputs = np.zeros((size, model.n_y)), np.zeros((size, model.n_u))
        self.before = np.zeros((size, model.n_u))
        self.before[0] = self.constants.u_before
        self.guess = self.constants.z_prior.copy()
        self.anchor: int | None = None
        self.order = 0  # the restart's position among the anchors
        self.best: list[np.ndarray] = []
        self.candidate = self.guess
        self.damping, self.nu, self.predicted = np.full(1, float(self.restart.damping)), np.full(1, 2.0), np.zeros(1)
        self.rollout: list[np.ndarray] = []  # the evaluation's, resumed across steps
        self.best_rollout: list[np.ndarray] = []  # the best iterate's, then resumed by the correction
        self.chunks = 0  # the evaluations' chunk calls so far
        self.reached = 0  # the step the correction's rollout has reached

    def _call(self, name: str, *arguments) -> list[np.ndarray]:
        return [
            np.asarray(r) for r in self.functions[name].call([ca.DM(np.asarray(a, dtype=float)) for a in arguments])
        ]

    def _accept(self, z: np.ndarray, p: np.ndarray, check: np.ndarray) -> None:
        if np.isfinite(check).all():  # a step that overflowed keeps the previous estimate
            self.z, self.p = z.reshape(-1), p

    def _fresh_rollout(self, z0: np.ndarray) -> list[np.ndarray]:
        n_z = z0.size
        return [z0, np.eye(n_z), np.zeros(1), np.zeros(n_z), np.zeros((n_z, n_z))]

    def _chunk(self, state: list[np.ndarray], start: int, residuals: range, cutoff: int) -> list[np.ndarray]:
        """``state`` rolled over the chunk of steps from ``start``: the residuals of the steps in
        ``residuals`` added, z advanced over the steps before ``cutoff`` (the others left as they are)."""
        steps, columns = np.arange(start, start + self.restart.chunk), slice(start, start + self.restart.chunk)
        masks = np.stack([(steps >= residuals.start) & (steps < residuals.stop), steps < cutoff]).astype(float)
        data = (self.outputs[columns].T, self.before[columns].T, self.inputs[columns].T, masks)
        return self._call("nat_map_chunk", *state, *data)

    def _evaluate(self) -> None:
        """This step's share of the evaluations: up to ``budget`` chunk calls, each rollout of
        y_0..y_anchor resumed where the last step stopped, an update at each rollout's end."""
        assert self.anchor is not None
        per, chunk = self.restart.evaluation_chunks(self.anchor), self.restart.chunk
        for _ in range(min(self.restart.budget, self.restart.count(self.order) * per - self.chunks)):
            position = self.chunks % per
            self.rollout = self._chunk(self.rollout, position * chunk, range(self.anchor + 1), self.anchor)
            self.chunks += 1
            if position == per - 1:
                self._update()

    def _update(self) -> None:
        _, _, cost, gradient, hessian = self.rollout
        best = self.best or [np.zeros_like(self.z), np.zeros(1), np.zeros_like(self.z), np.zeros_like(self.p)]
        state = (self.damping, self.nu, self.predicted)
        *kept, damping, nu, proposal, predicted, accepted = self._call(
            "nat_map_update", *best, *state, self.candidate, cost, gradient, hessian, float(bool(self.best))
        )
        if accepted.item() != 0:
            self.best_rollout = self.rollout
        self.best, self.candidate = kept, proposal.reshape(-1)
        self.damping, self.nu, self.predicted = damping, nu, predicted
        self.rollout = self._fresh_rollout(self.candidate)

    def _correct_towards(self, k: int) -> None:
        """Up to ``budget`` chunk calls of the best iterate's rollout, from the step it has
        reached towards k (its residuals since the anchor), then the restart once it is at k."""
        assert self.anchor is not None
        for _ in range(self.restart.budget):
            if self.reached == k:
                break
            self.best_rollout = self._chunk(self.best_rollout, self.reached, range(self.anchor + 1, k), k)
            self.reached = min(k, self.reached + self.restart.chunk)
        if self.reached == k:
            self._restart_here()

    def _restart_here(self) -> None:
        z_best, cost = self.best[0].reshape(-1), self.best[1]
        z_k, s_k, _, gradient, information = self.best_rollout
        z, p, check = self._call("nat_map_restart", z_k, s_k, z_best, gradient, information)
        if np.isfinite(check).all() and np.isfinite(cost).all():
            self.z = z.reshape(-1)
            if self.kalman.anchor_covariance == "posterior":
                self.p = p
            self.guess = z_best
        self.anchor, self.best, self.rollout, self.best_rollout = None, [], [], []

    def _begin(self, anchor: int) -> None:
        self.order = self.kalman.anchor_steps.index(anchor)
        self.anchor, self.best, self.damping = anchor, [], np.full(1, float(self.restart.damping))
        self.nu, self.predicted = np.full(1, 2.0), np.zeros(1)
        self.candidate = self._call("nat_map_start", self.guess)[0].reshape(-1)
        self.rollout, self.best_rollout, self.chunks, self.reached = self._fresh_rollout(self.candidate), [], 0, anchor

    def _evaluations_done(self) -> bool:
        assert self.anchor is not None
        return self.chunks == self.restart.count(self.order) * self.restart.evaluation_chunks(self.anchor)

    def step(self, y, u_before) -> np.ndarray:
        k = self.k
        if k > self.horizon:
            raise ValueError(f"step: the filter was built for a horizon of {self.horizon} steps; reset it")
        before = self.constants.u_before
        if k > 0:
            before = np.asarray(u_before, dtype=float).reshape(self.model.n_u)
            self.inputs[k - 1], self.before[k] = before, before
            self._accept(*self._call("nat_ekf_predict", self.z, self.p, before))
        if self.anchor is not None and self._evaluations_done():
            self._correct_towards(k)
        self._accept(*self._call("nat_ekf_correct", self.z, self.p, before, np.asarray(y, dtype=float)))
        self.outputs[k] = np.asarray(y, dtype=float).reshape(self.model.n_y)
        if k in self.kalman.anchor_steps:
            self._begin(k)
        if self.anchor is not None and not self._evaluations_done():
            self._evaluate()
        self.k += 1
        return self._call("nat_features", self.z, float(k))[0].reshape(-1)
