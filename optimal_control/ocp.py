"""The deterministic optimal control problem, parametric in (x0, w).

    min_{x, u}  sum_{k=0..N-1} l(x_{k+1}, u_k, w)
    s.t.        x_0 = x0,  x_{k+1} = F(x_k, u_k, w)  (multiple shooting, F from
                plants.discretization),  u_k in U,  x_k within the model's validity bounds.

One :class:`OcpSolver` builds its NLP once; every scenario only changes the parameter
vector p = (x0, w), so a worker process solves thousands of scenarios with one
symbolic build and one compiled library per NLP solver.

The decision vector is ordered by stage, (x_0, u_0, x_1, u_1, ..., x_N), and the
constraints too (the gap of stage k, then for k = 0 the initial condition), which is
the structure fatrop's Riccati recursion exploits; IPOPT solves the same NLP.  The
stage cost is written on the next-state *decision variable* rather than on
F(x_k, u_k): equal wherever the gaps are closed, and its derivatives are then free.

Primary solver (``nlp_solver``): fatrop by default, IPOPT on request.  Initial guesses
(``initial_guesses``, each a pure function of the scenario): an input profile and the
states of the plant simulated under it from x0 with the scenario's w, so the shooting
gaps start at zero.  With several guesses the primary solver runs from each and the
lowest re-simulated cost wins (a deterministic multi-start; ties go to the earlier
guess).  ``fixed_inputs``: the first k inputs are given (equal lower and upper bounds
in the same compiled NLP), so the plant passes exactly through the state they lead to
and the rest of the horizon is optimal from there (a relabel of a visited state).
Rescue, used only when no primary attempt succeeds: IPOPT from the first
guess (when the primary solver was not IPOPT), then IPOPT's adaptive barrier update
with twice the iteration budget from the input held at the upper bound of U.  A
scenario whose rescue fails too is recorded as failed; nothing raises.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from optimal_control.compiled import compiled_nlp
from plants.discretization import BatchPlant, rk4_step_function
from plants.model import PlantModel

SOLVED = "solved"
SOLVED_ON_FALLBACK = "solved_on_fallback"
FAILED = "failed"

NLP_SOLVERS = ("fatrop", "ipopt")

_IPOPT_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
FATROP_SUCCEEDED, FATROP_FAILED = "Fatrop_Succeeded", "Fatrop_Failed"

DEFAULT_IPOPT_OPTIONS: dict = {
    "max_iter": 1000,
    "tol": 1e-8,
    "print_level": 0,
    "sb": "yes",
    "linear_solver": "mumps",
}

FALLBACK_IPOPT_OPTIONS: dict = {"mu_strategy": "adaptive", "max_iter": 2000}

# mu_init 1e-2 (fatrop's default is 1e2): the guesses are feasible simulated
# trajectories, so a large initial barrier only spends iterations leaving them
# (benchmarks/solve_speed.py measured it on the training distribution).
# kappa_wplus 2 and delta_w0 1e-6 (fatrop's 8 and 1e-4): the reactor's Lagrangian
# Hessian is indefinite on most iterations, and fatrop's default inertia correction
# overshoots to a regularization of order 1 that turns its steps into short gradient
# steps; growing it by 2 from 1e-6 keeps it near the smallest that works (median
# iterations 72 -> 53 on 40 draws, and more often a better local optimum).
DEFAULT_FATROP_OPTIONS: dict = {
    "max_iter": 1000,
    "tol": 1e-8,
    "mu_init": 1e-2,
    "kappa_wplus": 2.0,
    "delta_w0": 1e-6,
    "print_level": 0,
}


def _constant(fraction: float) -> Callable[[PlantModel, int], np.ndarray]:
    def profile(model: PlantModel, horizon: int) -> np.ndarray:
        lower = np.asarray(model.input_lower, dtype=float)
        upper = np.asarray(model.input_upper, dtype=float)
        return np.broadcast_to(lower + fraction * (upper - lower), (horizon, model.n_u)).copy()

    return profile


def _lower_then_upper(model: PlantModel, horizon: int) -> np.ndarray:
    """One bang-bang switch a quarter into the horizon (wait, then drive)."""
    u = _constant(1.0)(model, horizon)
    u[: horizon // 4] = np.asarray(model.input_lower, dtype=float)
    return u


#: Initial input profiles by name; each depends on the model and horizon only, so a
#: scenario's result never depends on which other scenarios a worker solved.
INITIAL_GUESSES: dict[str, Callable[[PlantModel, int], np.ndarray]] = {
    "mid": _constant(0.5),
    "upper": _constant(1.0),
    "lower": _constant(0.0),
    "lower_then_upper": _lower_then_upper,
}


class SolverOptionError(ValueError):
    """A solver option that IPOPT or fatrop itself refuses (an unknown name, a wrong type)."""


def _option_check_nlp() -> dict:
    x = ca.MX.sym("x", 2)
    return {"x": x, "f": ca.sumsqr(x - 1), "g": x[0] - x[1]}


def _refusal(plugin: str, options: dict) -> str | None:
    """What ``plugin`` says of ``options`` on a two-variable NLP, None if it takes them:
    IPOPT checks its options when the solver is built, fatrop on its first solve."""
    settings: dict[str, Any] = {"print_time": False, "error_on_fail": False}
    if plugin == "fatrop":
        settings.update(structure_detection="auto", equality=[True], fatrop=options)
    else:
        settings["ipopt"] = options
    try:
        solver = ca.nlpsol("option_check", plugin, _option_check_nlp(), settings)
        if plugin == "fatrop":
            solver(x0=[0.0, 0.0], lbg=0.0, ubg=0.0)
    except RuntimeError as error:
        lines = [line.strip() for line in str(error).splitlines() if line.strip()]
        said = lines[-1].split(": ", 1)[-1] if lines else type(error).__name__
        # fatrop sets its options before it solves: a failure of the solve itself (of this
        # toy NLP, which is no optimal control problem) means they were all taken.
        return None if said == "An exception was raised in the solver." else said
    return None


def check_solver_options(nlp_solver: str, ipopt_options: dict, fatrop_options: dict) -> None:
    """Ask the solvers themselves whether they take a campaign's options, before anything
    is solved or written: a name or type IPOPT or fatrop refuses would fail every
    scenario on every retry.  IPOPT's are always checked (the rescue attempts use it),
    fatrop's when it is the campaign's solver.  Raises :class:`SolverOptionError`
    naming the option, what the solver said, and the fix."""
    checks = [("ipopt", "ipopt_options", DEFAULT_IPOPT_OPTIONS, dict(ipopt_options or {}))]
    if nlp_solver == "fatrop":
        checks.append(("fatrop", "fatrop_options", DEFAULT_FATROP_OPTIONS, dict(fatrop_options or {})))
    elif fatrop_options:
        checks.append(("fatrop", "fatrop_options", DEFAULT_FATROP_OPTIONS, dict(fatrop_options)))
    quiet: dict[str, dict] = {"ipopt": {"print_level": 0, "sb": "yes"}, "fatrop": {"print_level": 0}}
    for plugin, field_name, defaults, given in checks:
        if _refusal(plugin, {**defaults, **given, **quiet[plugin]}) is None:
            continue
        for name, value in given.items():
            said = _refusal(plugin, {**quiet[plugin], name: value})
            if said is not None:
                raise SolverOptionError(
                    f"{field_name}.{name}: {plugin} refuses it ({said}; given {value!r}); nothing was "
                    f"written. Fix or remove the option (the {plugin} documentation lists its options)."
                )
        said = _refusal(plugin, {**defaults, **given, **quiet[plugin]})
        raise SolverOptionError(f"{field_name}: {plugin} refuses these options together ({said}); nothing was written.")


@dataclass
class OcpSolution:
    """One scenario's result; arrays are NaN when nothing usable was found."""

    x: np.ndarray  # (N+1, n_x)
    u: np.ndarray  # (N, n_u)
    y: np.ndarray  # (N+1, n_y)
    cost: float
    outcome: str  # SOLVED, SOLVED_ON_FALLBACK or FAILED
    return_status: str  # the NLP solver's word for the attempt kept (or the last one)
    iterations: int  # over all attempts
    solve_time: float  # wall seconds over all attempts
    attempts: int = 1
    messages: list[str] = field(default_factory=list)
    start: int = -1  # index of the initial guess that won; -1 when rescued or failed
    start_cost_spread: float = float("nan")  # max - min cost over the starts that succeeded

    @property
    def succeeded(self) -> bool:
        return self.outcome in (SOLVED, SOLVED_ON_FALLBACK)


_WARM = "warm start"  # the guess name of a caller's initial_inputs


@dataclass(frozen=True)
class _Problem:
    """One scenario as :meth:`OcpSolver.solve` was asked to solve it."""

    x0: np.ndarray
    w: np.ndarray
    remaining: int | None
    initial_inputs: np.ndarray | None
    fixed_inputs: np.ndarray | None


@dataclass
class _SolveLog:
    """What one scenario's attempts cost and said, for its solution."""

    seconds: float = 0.0
    iterations: int = 0
    messages: list[str] = field(default_factory=list)
    status: str = "not_run"

    def finish(self, solution: OcpSolution) -> OcpSolution:
        solution.iterations = self.iterations
        solution.solve_time = self.seconds
        solution.attempts = len(self.messages)
        solution.messages = self.messages
        return solution


@dataclass(frozen=True)
class _Attempt:
    variant: str  # "primary", "ipopt" (rescue) or "fallback"
    plugin: str
    guess: str


class OcpSolver:
    """A reusable, parametric multiple-shooting NLP for one (model, N, dt, substeps)."""

    # Scenarios solved by any solver of this process: lets callers prove they solved none.
    solves_in_process = 0

    def __init__(
        self,
        model: PlantModel,
        horizon: int | None = None,
        dt: float | None = None,
        substeps: int | None = None,
        ipopt_options: dict | None = None,
        compile: bool = True,
        nlp_solver: str = "fatrop",
        fatrop_options: dict | None = None,
        initial_guesses: tuple[str, ...] | list[str] = ("mid",),
        stage_weighted: bool = False,
    ):
        """``stage_weighted``: the stage costs are weighted by a parameter (p = (x0, w,
        weights)), so one compiled NLP solves every shorter horizon ``solve(...,
        remaining=R)`` (weight 1 on the first R stages, 0 after) for shrinking-horizon
        NMPC.  Off by default: the default NLP is exactly the unweighted one."""
        self.model = model
        self.horizon = model.horizon if horizon is None else int(horizon)
        self.dt = model.dt if dt is None else float(dt)
        self.substeps = model.substeps if substeps is None else int(substeps)
        if self.horizon < 1:
            raise ValueError(f"horizon: must be >= 1, got {self.horizon}")
        if self.dt <= 0:
            raise ValueError(f"dt: must be > 0, got {self.dt}")
        if nlp_solver not in NLP_SOLVERS:
            raise ValueError(f"nlp_solver: must be one of {', '.join(NLP_SOLVERS)}; got {nlp_solver!r}")
        guesses = tuple(initial_guesses)
        unknown = [g for g in guesses if g not in INITIAL_GUESSES]
        if not guesses or unknown or len(set(guesses)) != len(guesses):
            raise ValueError(
                f"initial_guesses: a non-empty list of distinct names among "
                f"{', '.join(INITIAL_GUESSES)}; got {list(guesses)}"
            )
        self.nlp_solver = nlp_solver
        self.stage_weighted = bool(stage_weighted)
        self.initial_guesses = guesses
        self.ipopt_options = {**DEFAULT_IPOPT_OPTIONS, **(ipopt_options or {})}
        self.fatrop_options = {**DEFAULT_FATROP_OPTIONS, **(fatrop_options or {})}
        self.plant = BatchPlant(model, self.dt, self.substeps)
        self._solvers: dict[str, ca.Function] = {}
        self.compile = compile
        self._libraries: dict[str, str | None] = {}
        self._build()

    def _build(self) -> None:
        m, n = self.model, self.horizon
        step = rk4_step_function(m, self.dt, self.substeps)
        x_sym = ca.SX.sym("x", m.n_x)
        u_sym = ca.SX.sym("u", m.n_u)
        w_sym = ca.SX.sym("w", m.n_w)
        cost = ca.Function("cost", [x_sym, u_sym, w_sym], [m.stage_cost(x_sym, u_sym, w_sym)])

        stages = ca.MX.sym("stages", m.n_x + m.n_u, n)  # column k: (x_k, u_k)
        x_final = ca.MX.sym("x_N", m.n_x)
        x0 = ca.MX.sym("x0", m.n_x)
        w = ca.MX.sym("w", m.n_w)
        states, inputs = stages[: m.n_x, :], stages[m.n_x :, :]
        next_states = ca.horzcat(states[:, 1:], x_final)
        w_each = ca.repmat(w, 1, n)
        gaps = next_states - step.map(n)(states, inputs, w_each)
        constraints = ca.vertcat(gaps[:, 0], states[:, 0] - x0, ca.vec(gaps[:, 1:]))
        stage_costs = cost.map(n)(next_states, inputs, w_each)
        if self.stage_weighted:
            weights = ca.MX.sym("stage_weights", 1, n)
            parameters, objective = ca.vertcat(x0, w, weights.T), ca.sum2(weights * stage_costs)
        else:
            parameters, objective = ca.vertcat(x0, w), ca.sum2(stage_costs)
        self._nlp = {
            "x": ca.vertcat(ca.vec(stages), x_final),
            "p": parameters,
            "f": objective,
            "g": constraints,
        }
        self._structure = {"structure_detection": "auto", "equality": [True] * int(constraints.shape[0])}
        stage_lo = np.concatenate([m.lower_state_bounds, np.asarray(m.input_lower, dtype=float)])
        stage_hi = np.concatenate([m.upper_state_bounds, np.asarray(m.input_upper, dtype=float)])
        self._lbx = np.concatenate([np.tile(stage_lo, n), m.lower_state_bounds])
        self._ubx = np.concatenate([np.tile(stage_hi, n), m.upper_state_bounds])
        self._lbg = np.zeros(constraints.shape[0])
        self._ubg = np.zeros(constraints.shape[0])

    def _library(self, plugin: str):
        if plugin not in self._libraries:
            options = self._structure if plugin == "fatrop" else {}
            self._libraries[plugin] = (
                compiled_nlp(self._nlp, f"ocp_{plugin}", plugin, options) if self.compile else None
            )
        return self._libraries[plugin] or self._nlp

    def _solver(self, variant: str) -> ca.Function:
        """The NLP solver of an attempt variant, built (and compiled) once per process."""
        if variant not in self._solvers:
            self._solvers[variant] = self._new_solver(variant)
        return self._solvers[variant]

    def _new_solver(self, variant: str) -> ca.Function:
        """A new solver instance over the variant's compiled library (~20 ms, no compile)."""
        plugin = self.nlp_solver if variant == "primary" else "ipopt"
        common: dict[str, Any] = {"print_time": False, "error_on_fail": False}
        if plugin == "fatrop":
            options = {**common, **self._structure, "fatrop": dict(self.fatrop_options)}
        else:
            ipopt = dict(self.ipopt_options)
            if variant == "fallback":
                ipopt.update(FALLBACK_IPOPT_OPTIONS)
                ipopt["max_iter"] = 2 * int(self.ipopt_options["max_iter"])
            options = {**common, "ipopt": ipopt}
        return ca.nlpsol(f"ocp_{variant}", plugin, self._library(plugin), options)

    def prepare(self) -> None:
        """Build the primary solver now (code generation, compile or cache load)."""
        self._solver("primary")

    def initial_guess(
        self,
        x0: np.ndarray,
        w: np.ndarray,
        guess: str,
        remaining: int | None = None,
        initial_inputs: np.ndarray | None = None,
        fixed_inputs: np.ndarray | None = None,
    ) -> np.ndarray:
        """Decision vector: the named input profile and its simulated states.

        With ``remaining`` R < N (stage-weighted NLP) the profile is that of a horizon-R
        problem, held at its last input on the unweighted stages; ``initial_inputs``
        (R, n_u), when given, replaces the profile (a warm start); ``fixed_inputs``
        (k, n_u) replace its first k inputs."""
        if remaining is None or remaining == self.horizon:
            u = (
                INITIAL_GUESSES[guess](self.model, self.horizon)
                if initial_inputs is None
                else np.asarray(initial_inputs, dtype=float).reshape(self.horizon, self.model.n_u)
            )
        else:
            head = (
                INITIAL_GUESSES[guess](self.model, remaining)
                if initial_inputs is None
                else np.asarray(initial_inputs, dtype=float).reshape(remaining, self.model.n_u)
            )
            u = np.concatenate([head, np.repeat(head[-1:], self.horizon - remaining, axis=0)])
        if fixed_inputs is not None and len(fixed_inputs):
            u = np.concatenate([fixed_inputs, u[len(fixed_inputs) :]])
        x, _, _ = self.plant.simulate(x0[None], u[None], w[None])
        x = np.clip(x[0], self.model.lower_state_bounds, self.model.upper_state_bounds)
        decision = np.concatenate([np.hstack([x[:-1], u]).reshape(-1), x[-1]])
        return np.nan_to_num(decision, nan=0.0, posinf=0.0, neginf=0.0)

    def _attempts(self) -> tuple[list[_Attempt], list[_Attempt]]:
        primary = [_Attempt("primary", self.nlp_solver, g) for g in self.initial_guesses]
        rescue = [_Attempt("fallback", "ipopt", "upper")]
        if self.nlp_solver != "ipopt":
            rescue.insert(0, _Attempt("ipopt", "ipopt", self.initial_guesses[0]))
        return primary, rescue

    def _input_bounds(self, fixed_inputs: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        if fixed_inputs is None or not len(fixed_inputs):
            return self._lbx, self._ubx
        m, stride = self.model, self.model.n_x + self.model.n_u
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        for k, u_k in enumerate(fixed_inputs):
            lbx[k * stride + m.n_x : (k + 1) * stride] = u_k
            ubx[k * stride + m.n_x : (k + 1) * stride] = u_k
        return lbx, ubx

    def _fixed(self, fixed_inputs) -> np.ndarray | None:
        """``fixed_inputs`` as an admissible (k, n_u) array, k in [0, N), or None."""
        if fixed_inputs is None:
            return None
        m = self.model
        fixed = np.asarray(fixed_inputs, dtype=float).reshape(-1, m.n_u)
        if not len(fixed) < self.horizon:
            raise ValueError(f"fixed_inputs: at most N - 1 = {self.horizon - 1} inputs, got {len(fixed)}")
        if not np.all(np.isfinite(fixed)):
            raise ValueError("fixed_inputs: every input must be a finite number")
        lower, upper = np.asarray(m.input_lower, dtype=float), np.asarray(m.input_upper, dtype=float)
        if np.any(fixed < lower - 1e-9) or np.any(fixed > upper + 1e-9):
            raise ValueError(f"fixed_inputs: must lie in U = [{list(lower)}, {list(upper)}]")
        return np.clip(fixed, lower, upper)

    def _run(
        self, attempt: _Attempt, x0, w, remaining=None, initial_inputs=None, fixed_inputs=None
    ) -> tuple[np.ndarray | None, str, int]:
        # Measured: after a solve with some inputs fixed (equal bounds), fatrop's instance
        # answers later solves differently, its first solve differently from the next.
        # So a relabel gets an instance of its own, and its result does not depend on
        # what the process solved before; the shared instances never see fixed inputs.
        fixed = fixed_inputs is not None and len(fixed_inputs) > 0
        solver = self._new_solver(attempt.variant) if fixed else self._solver(attempt.variant)
        parameters = [x0, w]
        if self.stage_weighted:
            parameters.append((np.arange(self.horizon) < remaining).astype(float))
        lbx, ubx = self._input_bounds(fixed_inputs)
        try:
            guess = self.initial_guess(
                x0, w, attempt.guess, remaining, initial_inputs if attempt.guess == _WARM else None, fixed_inputs
            )
            result = solver(x0=guess, p=np.concatenate(parameters), lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg)
            stats = solver.stats()
        except Exception as error:  # CasADi raises RuntimeError on NaN evaluations
            return None, f"exception: {error}", 0
        iterations = int(stats.get("iter_count", 0))
        if attempt.plugin == "fatrop":
            succeeded = bool(stats.get("success", False))
            status = FATROP_SUCCEEDED if succeeded else FATROP_FAILED
        else:
            status = str(stats.get("return_status", "unknown"))
            succeeded = status in _IPOPT_SUCCESS
        decision = np.asarray(result["x"]).reshape(-1)
        if not succeeded or not np.all(np.isfinite(decision)):
            return None, status, iterations
        return decision, status, iterations

    def solve(
        self,
        x0,
        w,
        *,
        remaining: int | None = None,
        initial_inputs: np.ndarray | None = None,
        fixed_inputs: np.ndarray | None = None,
        guesses: bool = True,
    ) -> OcpSolution:
        """Solve one scenario; never raises on a numerical failure.

        ``remaining`` (stage-weighted solvers only): solve the horizon-R problem from
        x0, R in [1, N]; the solution holds R inputs.  ``initial_inputs`` (R, n_u): an
        extra first start (a warm start, e.g. the previous plan shifted).
        ``fixed_inputs`` (k, n_u), k < N, inputs in U: u_0 ... u_(k-1) are these (a
        relabel); the solution holds all N inputs, the cost is that of the whole horizon.
        With both, ``initial_inputs`` (N, n_u) is the first start (its first k replaced).
        ``guesses`` False (only with ``initial_inputs``): the warm start is the only one."""
        fixed_inputs = self._fixed(fixed_inputs)
        remaining = self._checked_remaining(remaining, initial_inputs, fixed_inputs, guesses)
        OcpSolver.solves_in_process += 1
        x0 = np.asarray(x0, dtype=float).reshape(self.model.n_x)
        w = np.asarray(w, dtype=float).reshape(self.model.n_w)
        primary, rescue = self._attempts()
        if not guesses:
            primary = []
        if initial_inputs is not None:
            primary.insert(0, _Attempt("primary", self.nlp_solver, _WARM))
        problem = _Problem(x0, w, remaining, initial_inputs, fixed_inputs)
        log = _SolveLog()
        successes: list[tuple[float, int, OcpSolution]] = []
        for index, attempt in enumerate(primary):
            decision = self._timed_attempt(attempt, problem, log)
            if decision is not None:
                solution = self._timed_solution(decision, SOLVED, problem, log)
                successes.append((solution.cost, index, solution))
        if successes:
            costs = [cost for cost, _, _ in successes]
            _, index, best = min(successes, key=lambda item: (item[0], item[1]))
            best.start, best.start_cost_spread = index, float(max(costs) - min(costs))
            return log.finish(best)
        for attempt in rescue:
            decision = self._timed_attempt(attempt, problem, log)
            if decision is not None:
                return log.finish(self._timed_solution(decision, SOLVED_ON_FALLBACK, problem, log))
        return log.finish(self._failed(log.status, remaining))

    def _checked_remaining(self, remaining, initial_inputs, fixed_inputs, guesses: bool) -> int | None:
        """``remaining`` checked against the other arguments of :meth:`solve`; a
        stage-weighted solver's default is the whole horizon."""
        if fixed_inputs is not None and remaining is not None:
            raise ValueError("fixed_inputs: not with remaining (a relabel spans the whole horizon)")
        if not guesses and initial_inputs is None:
            raise ValueError("guesses: False needs initial_inputs (a solve needs a start)")
        if remaining is not None and not self.stage_weighted:
            raise ValueError("remaining: needs an OcpSolver built with stage_weighted=True")
        if remaining is not None and not 1 <= int(remaining) <= self.horizon:
            raise ValueError(f"remaining: must be in [1, {self.horizon}], got {remaining}")
        return self.horizon if self.stage_weighted and remaining is None else remaining

    def _timed_attempt(self, attempt: _Attempt, problem: _Problem, log: _SolveLog) -> np.ndarray | None:
        """One attempt's decision vector (None when it failed), its cost in ``log``."""
        # Built (and compiled) once per process, lazily (a rescue solver only when a
        # scenario needs it), and never inside the timing.
        self._solver(attempt.variant)
        started = time.perf_counter()
        decision, log.status, used = self._run(
            attempt, problem.x0, problem.w, problem.remaining, problem.initial_inputs, problem.fixed_inputs
        )
        log.seconds += time.perf_counter() - started
        log.iterations += used
        log.messages.append(f"{attempt.variant}[{attempt.guess}]: {log.status}")
        return decision

    def _timed_solution(self, decision: np.ndarray, outcome: str, problem: _Problem, log: _SolveLog) -> OcpSolution:
        """The solution of a successful attempt; its re-simulation counts as solve time."""
        started = time.perf_counter()
        solution = self._solution(decision, problem.w, outcome, log.status, problem.remaining, problem.fixed_inputs)
        log.seconds += time.perf_counter() - started
        return solution

    def _solution(self, decision, w, outcome, status, remaining=None, fixed_inputs=None) -> OcpSolution:
        m, n = self.model, self.horizon
        stages = decision[: (m.n_x + m.n_u) * n].reshape(n, m.n_x + m.n_u)
        if remaining is not None:  # the unweighted stages past the horizon are free
            n, stages = remaining, stages[:remaining]
        # IPOPT and fatrop relax bounds by ~1e-8; store admissible inputs.
        u = np.clip(stages[:, m.n_x :], np.asarray(m.input_lower, dtype=float), np.asarray(m.input_upper, dtype=float))
        if fixed_inputs is not None and len(fixed_inputs):
            u[: len(fixed_inputs)] = fixed_inputs
        # Report the cost and outputs of the inputs re-simulated from x0, so what is
        # stored is exactly what these inputs do to the discrete plant (the NLP's
        # shooting gaps are closed only to the solver's tolerance).
        x_sim, y_sim, cost = self.plant.simulate(stages[:1, : m.n_x], u[None], w[None])
        return OcpSolution(
            x=x_sim[0],
            u=u,
            y=y_sim[0],
            cost=float(cost[0]),
            outcome=outcome,
            return_status=status,
            iterations=0,
            solve_time=0.0,
        )

    def _failed(self, status, remaining=None) -> OcpSolution:
        m, n = self.model, self.horizon if remaining is None else remaining
        return OcpSolution(
            x=np.full((n + 1, m.n_x), np.nan),
            u=np.full((n, m.n_u), np.nan),
            y=np.full((n + 1, m.n_y), np.nan),
            cost=float("nan"),
            outcome=FAILED,
            return_status=status,
            iterations=0,
            solve_time=0.0,
        )
