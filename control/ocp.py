"""The deterministic optimal control problem, parametric in (x0, w).

    min_{x, u}  sum_{k=0..N-1} l(x_{k+1}, u_k, w)
    s.t.        x_0 = x0,  x_{k+1} = F(x_k, u_k, w)  (multiple shooting, F from
                control.discretization),  u_k in U,  x_k within the model's validity bounds.

One :class:`OcpSolver` builds its IPOPT ``nlpsol`` once; every scenario only changes
the parameter vector p = (x0, w), the bounds stay, so a worker process solves
thousands of scenarios with one symbolic build.

Initial guess (documented contract): the input held at the middle of U for the whole
horizon, and the states of the plant simulated under that input from x0 with the
scenario's w, so the shooting gaps start at zero.  Fallback, used once when IPOPT
does not report success: the input held at the upper bound of U (the plant's
economic optimum is mostly there) with its simulated states, and IPOPT's adaptive
barrier update with twice the iteration budget.  A scenario whose fallback fails
too is recorded as failed; nothing raises.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from control.compiled import compiled_nlp
from control.discretization import BatchPlant, rk4_step_function
from control.model import PlantModel

SOLVED = "solved"
SOLVED_ON_FALLBACK = "solved_on_fallback"
FAILED = "failed"

_IPOPT_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}

DEFAULT_IPOPT_OPTIONS: dict = {
    "max_iter": 1000,
    "tol": 1e-8,
    "print_level": 0,
    "sb": "yes",
    "linear_solver": "mumps",
}

FALLBACK_IPOPT_OPTIONS: dict = {"mu_strategy": "adaptive", "max_iter": 2000}


@dataclass
class OcpSolution:
    """One scenario's result; arrays are NaN when nothing usable was found."""

    x: np.ndarray  # (N+1, n_x)
    u: np.ndarray  # (N, n_u)
    y: np.ndarray  # (N+1, n_y)
    cost: float
    outcome: str  # SOLVED, SOLVED_ON_FALLBACK or FAILED
    return_status: str  # IPOPT's word for the last attempt
    iterations: int  # over all attempts
    solve_time: float  # wall seconds over all attempts
    attempts: int = 1
    messages: list[str] = field(default_factory=list)

    @property
    def succeeded(self) -> bool:
        return self.outcome in (SOLVED, SOLVED_ON_FALLBACK)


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
    ):
        self.model = model
        self.horizon = model.horizon if horizon is None else int(horizon)
        self.dt = model.dt if dt is None else float(dt)
        self.substeps = model.substeps if substeps is None else int(substeps)
        if self.horizon < 1:
            raise ValueError(f"horizon: must be >= 1, got {self.horizon}")
        if self.dt <= 0:
            raise ValueError(f"dt: must be > 0, got {self.dt}")
        self.ipopt_options = {**DEFAULT_IPOPT_OPTIONS, **(ipopt_options or {})}
        self.plant = BatchPlant(model, self.dt, self.substeps)
        self._solvers: dict[str, ca.Function] = {}
        self.compile = compile
        self._library: str | None = None
        self._build()

    def _build(self) -> None:
        m, n = self.model, self.horizon
        step = rk4_step_function(m, self.dt, self.substeps)
        X = ca.MX.sym("X", m.n_x, n + 1)
        U = ca.MX.sym("U", m.n_u, n)
        x0 = ca.MX.sym("x0", m.n_x)
        w = ca.MX.sym("w", m.n_w)

        x_sym = ca.SX.sym("x", m.n_x)
        u_sym = ca.SX.sym("u", m.n_u)
        w_sym = ca.SX.sym("w", m.n_w)
        interval = ca.Function(
            "interval",
            [x_sym, u_sym, w_sym],
            [step(x_sym, u_sym, w_sym), m.stage_cost(step(x_sym, u_sym, w_sym), u_sym, w_sym)],
        )
        x_next, costs = interval.map(n)(X[:, :n], U, ca.repmat(w, 1, n))
        gaps = x_next - X[:, 1:]
        self._nlp = {
            "x": ca.vertcat(ca.vec(X), ca.vec(U)),
            "p": ca.vertcat(x0, w),
            "f": ca.sum2(costs),
            "g": ca.vertcat(X[:, 0] - x0, ca.vec(gaps)),
        }
        n_dec_x = m.n_x * (n + 1)
        self._n_dec_x = n_dec_x
        state_lo = np.tile(m.lower_state_bounds, n + 1)
        state_hi = np.tile(m.upper_state_bounds, n + 1)
        input_lo = np.tile(np.asarray(m.input_lower, dtype=float), n)
        input_hi = np.tile(np.asarray(m.input_upper, dtype=float), n)
        self._lbx = np.concatenate([state_lo, input_lo])
        self._ubx = np.concatenate([state_hi, input_hi])
        n_g = m.n_x * (n + 1)
        self._lbg = np.zeros(n_g)
        self._ubg = np.zeros(n_g)

    def _solver(self, variant: str) -> ca.Function:
        if variant not in self._solvers:
            options = dict(self.ipopt_options)
            if variant == "fallback":
                options.update(FALLBACK_IPOPT_OPTIONS)
                options["max_iter"] = 2 * int(self.ipopt_options["max_iter"])
            if self.compile and self._library is None:
                self._library = compiled_nlp(self._nlp, "ocp")
            self._solvers[variant] = ca.nlpsol(
                f"ocp_{variant}",
                "ipopt",
                self._library or self._nlp,
                {"ipopt": options, "print_time": False, "error_on_fail": False},
            )
        return self._solvers[variant]

    def initial_guess(self, x0: np.ndarray, w: np.ndarray, u_level: np.ndarray) -> np.ndarray:
        """Decision vector: constant input ``u_level`` and its simulated states."""
        u = np.broadcast_to(u_level, (self.horizon, self.model.n_u))[None].copy()
        x, _, _ = self.plant.simulate(x0[None], u, w[None])
        x = np.clip(x[0], self.model.lower_state_bounds, self.model.upper_state_bounds)
        return np.concatenate([x.reshape(-1), u[0].reshape(-1)])

    def solve(self, x0, w) -> OcpSolution:
        """Solve one scenario; never raises on a numerical failure."""
        OcpSolver.solves_in_process += 1
        x0 = np.asarray(x0, dtype=float).reshape(self.model.n_x)
        w = np.asarray(w, dtype=float).reshape(self.model.n_w)
        lower = np.asarray(self.model.input_lower, dtype=float)
        upper = np.asarray(self.model.input_upper, dtype=float)
        attempts = [("primary", 0.5 * (lower + upper)), ("fallback", upper)]
        total_iterations, total_time, messages = 0, 0.0, []
        for attempt, (variant, u_level) in enumerate(attempts, start=1):
            solver = self._solver(variant)  # built (and compiled) once, outside the timing
            started = time.perf_counter()
            try:
                guess = self.initial_guess(x0, w, u_level)
                if not np.all(np.isfinite(guess)):
                    guess = np.nan_to_num(guess, nan=0.0, posinf=0.0, neginf=0.0)
                result = solver(
                    x0=guess,
                    p=np.concatenate([x0, w]),
                    lbx=self._lbx,
                    ubx=self._ubx,
                    lbg=self._lbg,
                    ubg=self._ubg,
                )
                stats = solver.stats()
                return_status = str(stats.get("return_status", "unknown"))
                iterations = int(stats.get("iter_count", 0))
            except Exception as error:  # CasADi raises RuntimeError on NaN evaluations
                result, return_status, iterations = None, f"exception: {error}", 0
            total_time += time.perf_counter() - started
            total_iterations += iterations
            messages.append(f"{variant}: {return_status}")
            if result is not None and return_status in _IPOPT_SUCCESS:
                decision = np.asarray(result["x"]).reshape(-1)
                if np.all(np.isfinite(decision)):
                    return self._solution(
                        decision,
                        w,
                        SOLVED if attempt == 1 else SOLVED_ON_FALLBACK,
                        return_status,
                        total_iterations,
                        total_time,
                        attempt,
                        messages,
                    )
        return self._failed(return_status, total_iterations, total_time, len(attempts), messages)

    def _solution(self, decision, w, outcome, status, iterations, seconds, attempts, messages):
        m, n = self.model, self.horizon
        x = decision[: self._n_dec_x].reshape(n + 1, m.n_x)
        # IPOPT relaxes bounds by ~1e-8 (bound_relax_factor); store admissible inputs.
        u = np.clip(
            decision[self._n_dec_x :].reshape(n, m.n_u),
            np.asarray(m.input_lower, dtype=float),
            np.asarray(m.input_upper, dtype=float),
        )
        # Report the cost and outputs of the inputs re-simulated from x0, so what is
        # stored is exactly what these inputs do to the discrete plant (the NLP's
        # shooting gaps are closed only to IPOPT's tolerance).
        x_sim, y_sim, cost = self.plant.simulate(x[:1], u[None], w[None])
        return OcpSolution(
            x=x_sim[0],
            u=u,
            y=y_sim[0],
            cost=float(cost[0]),
            outcome=outcome,
            return_status=status,
            iterations=iterations,
            solve_time=seconds,
            attempts=attempts,
            messages=messages,
        )

    def _failed(self, status, iterations, seconds, attempts, messages) -> OcpSolution:
        m, n = self.model, self.horizon
        return OcpSolution(
            x=np.full((n + 1, m.n_x), np.nan),
            u=np.full((n, m.n_u), np.nan),
            y=np.full((n + 1, m.n_y), np.nan),
            cost=float("nan"),
            outcome=FAILED,
            return_status=status,
            iterations=iterations,
            solve_time=seconds,
            attempts=attempts,
            messages=messages,
        )
