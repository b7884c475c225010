"""Closed-loop controllers behind one interface, each labelled with what it knows,
run on a batch of (x0, w) by one closed loop.

What a controller may read is enforced, not promised: :func:`simulate_controllers`
hands each controller an :class:`Observation` holding only what its
:class:`Knowledge` names (the outputs so far and its own past inputs always; x0, the
state at every step, the true w only when labelled so).

Controllers here:

* :class:`OpenLoopReplay`: a precomputed input sequence per scenario applied blindly:
  the ideal (the open-loop optimum of x0 under the true w: J*, knows x0 and w) or the
  *nominal replay* (the optimum of x0 under w0, which ``nominal.zarr`` holds; knows x0).
* :class:`WindowFeedback`: the paper's output feedback on windows of M + 1 outputs (the
  learned one, or the paper's nominal learner), exactly as
  :func:`closed_loop.simulation.simulate_closed_loops` runs it; ``clock=True`` appends
  the time index k to its features (a real controller knows its clock).
* :class:`ShrinkingHorizonNmpc`: re-solves the OCP with the model's w0 from the
  measured state over the remaining N - k steps every K steps and applies the plan in
  between (knows the state).
* :class:`CertaintyEquivalenceNmpc`: the same NMPC from the estimate of a
  :class:`closed_loop.estimation.FullInformationEstimator` (state and w from the outputs so
  far), with the estimated w (knows outputs only).

The plant loop is :func:`closed_loop.simulation.simulate_closed_loops`' arithmetic:
measure y_k (under the previous input), choose u_k, clip to U, step, add the stage
cost; all controllers' copies of the batch advance in one plant call per step, so a
controller's result does not depend on which others ran with it.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from closed_loop.estimation import FullInformationEstimator
from closed_loop.features import FeatureMap, OnlineFeatures
from closed_loop.feedback import Feedback, Warmup, batch_of_scenarios, warmup_input, window_features
from closed_loop.metrics import step_time_summary
from closed_loop.windows import append_clock
from optimal_control.ocp import OcpSolver
from plants.discretization import batch_plant
from plants.model import PlantModel


@dataclass(frozen=True)
class Knowledge:
    """What a controller knows beyond the outputs so far and its own past inputs."""

    x0: bool = False  # the initial state, once
    state: bool = False  # the state at every step
    w: bool = False  # the true parameters

    def label(self) -> str:
        known = [name for name, flag in (("x0", self.x0), ("state", self.state), ("w", self.w)) if flag]
        return "outputs + " + ", ".join(known) if known else "outputs only"


@dataclass(frozen=True)
class Observation:
    """What a controller sees at step k; fields it does not know are None."""

    k: int
    y: np.ndarray  # (B, k+1, n_y): y_0..y_k
    u: np.ndarray  # (B, k, n_u): u_0..u_{k-1}, as applied (clipped)
    x0: np.ndarray | None = None  # (B, n_x)
    x: np.ndarray | None = None  # (B, n_x): x_k
    w: np.ndarray | None = None  # (B, n_w)


class Controller(ABC):
    name: str
    knows: Knowledge
    #: Whether its inputs depend on the readings y (what a lost reading can disturb).
    reads_outputs: bool = True
    #: Seconds per scenario of the last act() call, (B,), when the controller timed its
    #: scenarios one by one (NMPC); otherwise the loop divides the call's time by B.
    last_scenario_seconds: np.ndarray | None = None

    def start(self, model: PlantModel, horizon: int, batch: int) -> None:  # noqa: B027 - an optional hook
        """Called once before step 0; a controller with nothing to prepare need not define it."""

    @abstractmethod
    def act(self, observation: Observation) -> np.ndarray:
        """Inputs (B, n_u) for step k."""


class OpenLoopReplay(Controller):
    reads_outputs = False

    def __init__(self, name: str, inputs: np.ndarray, knows: Knowledge = Knowledge(x0=True)):
        self.name, self.knows = name, knows
        self.inputs = np.asarray(inputs, dtype=float)

    def start(self, model, horizon, batch):
        if self.inputs.shape != (batch, horizon, model.n_u):
            raise ValueError(
                f"{self.name}: inputs must have shape ({batch}, {horizon}, {model.n_u}), got {self.inputs.shape}"
            )

    def act(self, observation):
        return self.inputs[:, observation.k]


class WindowFeedback(Controller):
    """The paper's output feedback; features as in the training set (and the closed loop)."""

    def __init__(
        self,
        name: str,
        feedback: Feedback,
        M: int,
        *,
        past_inputs: bool = False,
        warmup: Warmup = Warmup(),
        clock: bool = False,
    ):
        if M < 0:
            raise ValueError(f"M: must be >= 0, got {M}")
        self.name, self.knows = name, Knowledge()
        self.feedback, self.M, self.past_inputs, self.warmup, self.clock = feedback, M, past_inputs, warmup, clock

    def start(self, model, horizon, batch):
        self.model, self.batch = model, batch
        self.lower = np.asarray(model.input_lower, dtype=float)
        self.upper = np.asarray(model.input_upper, dtype=float)

    def act(self, observation):
        k = observation.k
        fixed = warmup_input(self.warmup, k, self.batch, self.model.n_u) if k < self.M else None
        if fixed is not None:
            return fixed
        features = window_features(observation.y, observation.u, k, self.M, self.past_inputs, self.lower, self.upper)
        if self.clock:
            features = append_clock(features, k)
        return np.asarray(self.feedback(features), dtype=float).reshape(self.batch, self.model.n_u)


class PolicyFeedback(Controller):
    """A learned policy of a :class:`~closed_loop.features.FeatureMap`'s features: the
    window maps and ``estimate+clock`` need only the outputs; ``state+w+clock`` is the
    oracle that reads the true state and w."""

    def __init__(self, name: str, policy: Feedback, feature_map: FeatureMap):
        self.name, self.policy, self.feature_map = name, policy, feature_map
        self.knows = Knowledge(state=True, w=True) if feature_map.needs_state_and_w else Knowledge()
        self.reads_outputs = not feature_map.needs_state_and_w

    def start(self, model, horizon, batch):
        self.model, self.batch = model, batch
        self.features = OnlineFeatures(self.feature_map, model)
        self.features.start(batch)

    def act(self, observation):
        features = self.features.at(observation.k, observation.y, observation.u, observation.x, observation.w)
        return np.asarray(self.policy(features), dtype=float).reshape(self.batch, self.model.n_u)


class HorizonSolvers:
    """OCP solves from a state over R remaining steps, R = 1..N, for shrinking-horizon NMPC.

    ``mode="per_horizon"``: one :class:`OcpSolver` per R, built when first needed (a
    compiled library each, cached on disk); ``mode="weighted"``: one stage-weighted
    NLP of length N for every R.  ``benchmarks/shrinking_horizon.py`` measures both:
    per solve the per-horizon NLP is faster the shorter R is (the weighted one always
    carries N stages), at the price of a build per R.
    """

    MODES = ("per_horizon", "weighted")

    def __init__(self, model: PlantModel, horizon: int, *, mode: str = "per_horizon", **solver_options):
        if mode not in self.MODES:
            raise ValueError(f"mode: must be one of {', '.join(self.MODES)}; got {mode!r}")
        self.model, self.horizon, self.mode, self.options = model, int(horizon), mode, solver_options
        self._solvers: dict[int, OcpSolver] = {}

    def solver(self, remaining: int) -> OcpSolver:
        key = self.horizon if self.mode == "weighted" else remaining
        if key not in self._solvers:
            if self.mode == "weighted":
                self._solvers[key] = OcpSolver(self.model, horizon=self.horizon, stage_weighted=True, **self.options)
            else:
                self._solvers[key] = OcpSolver(self.model, horizon=remaining, **self.options)
            self._solvers[key].prepare()  # builds stay out of the on-line timing
        return self._solvers[key]

    def solve(self, x, w, remaining: int, initial_inputs=None):
        solver = self.solver(remaining)
        if self.mode == "weighted":
            return solver.solve(x, w, remaining=remaining, initial_inputs=initial_inputs)
        return solver.solve(x, w, initial_inputs=initial_inputs)


class _RecedingPlan(Controller):
    """Shared NMPC machinery: every K steps a new plan per scenario from (x_k, w) of a
    source; the plan's inputs in between.  A failed solve keeps the previous plan (or
    the middle of U when there is none); ``failed_solves`` counts them, and
    ``failed_solves_by_scenario`` per scenario of the batch."""

    def __init__(self, name: str, solvers: HorizonSolvers, every: int, knows: Knowledge, warm_start: bool = True):
        if every < 1:
            raise ValueError(f"every (K): must be >= 1, got {every}")
        self.name, self.solvers, self.every, self.knows, self.warm_start = name, solvers, int(every), knows, warm_start
        self.failed_solves = 0

    def start(self, model, horizon, batch):
        if horizon != self.solvers.horizon:
            raise ValueError(
                f"{self.name}: closed-loop horizon {horizon} differs from the NMPC's {self.solvers.horizon}"
            )
        self.model, self.horizon, self.batch = model, horizon, batch
        middle = 0.5 * (np.asarray(model.input_lower, dtype=float) + np.asarray(model.input_upper, dtype=float))
        self.plan = np.broadcast_to(middle, (batch, horizon, model.n_u)).copy()  # indexed by absolute k
        self.failed_solves = 0
        self.failed_solves_by_scenario = np.zeros(batch, dtype=int)

    @abstractmethod
    def _state_and_w(self, observation: Observation, j: int) -> tuple[np.ndarray, np.ndarray]:
        """(x_k, w) the plan of scenario j is solved from."""

    def act(self, observation):
        k = observation.k
        self.last_scenario_seconds = None  # a step that reads the plan: the loop times it
        if k % self.every == 0:
            seconds = np.zeros(self.batch)
            remaining = self.horizon - k
            for j in range(self.batch):
                started = time.perf_counter()
                x_k, w = self._state_and_w(observation, j)
                guess = self.plan[j, k:] if (self.warm_start and k > 0) else None
                solution = self.solvers.solve(x_k, w, remaining, initial_inputs=guess)
                if solution.succeeded:
                    self.plan[j, k:] = solution.u
                else:
                    self.failed_solves += 1
                    self.failed_solves_by_scenario[j] += 1
                seconds[j] = time.perf_counter() - started
            self.last_scenario_seconds = seconds
        return self.plan[:, k]


class ShrinkingHorizonNmpc(_RecedingPlan):
    """Nominal NMPC with the measured state: w0, re-solved every K steps."""

    reads_outputs = False

    def __init__(self, solvers: HorizonSolvers, every: int = 1, name: str | None = None, **kwargs):
        super().__init__(name or f"nominal NMPC (state, K={every})", solvers, every, Knowledge(state=True), **kwargs)
        self.w0 = np.asarray(solvers.model.w_nominal, dtype=float)

    def _state_and_w(self, observation, j):
        return observation.x[j], self.w0


class CertaintyEquivalenceNmpc(_RecedingPlan):
    """Output feedback: full-information estimate of (x_k, w), then the NMPC with both."""

    def __init__(
        self,
        solvers: HorizonSolvers,
        estimator: FullInformationEstimator,
        every: int = 1,
        name: str | None = None,
        **kwargs,
    ):
        super().__init__(name or f"CE output NMPC (K={every})", solvers, every, Knowledge(), **kwargs)
        self.estimator = estimator

    def start(self, model, horizon, batch):
        super().start(model, horizon, batch)
        if self.estimator.horizon != horizon:
            raise ValueError(f"{self.name}: estimator horizon {self.estimator.horizon} differs from {horizon}")
        self.guesses = [None] * batch
        self.failed_estimates = 0
        self.failed_estimates_by_scenario = np.zeros(batch, dtype=int)
        self.estimates_w = np.full((batch, model.n_w), np.nan)

    def _state_and_w(self, observation, j):
        estimate = self.estimator.estimate(observation.y[j], observation.u[j], guess=self.guesses[j])
        if not estimate.succeeded:
            self.failed_estimates += 1
            self.failed_estimates_by_scenario[j] += 1
        self.guesses[j] = (estimate.x0, estimate.w)
        self.estimates_w[j] = estimate.w
        return estimate.x[-1], estimate.w


@dataclass
class ControllerResult:
    name: str
    knows: Knowledge
    x: np.ndarray  # (B, N+1, n_x)
    u: np.ndarray  # (B, N, n_u)
    y: np.ndarray  # (B, N+1, n_y)
    cost: np.ndarray  # (B,)
    left_validity: np.ndarray  # (B,)
    step_seconds: np.ndarray = field(repr=False)  # (N, B): wall seconds per scenario and step
    held_steps: np.ndarray | None = None  # (B,): steps whose reading was lost and the input held

    def step_time(self) -> dict:
        """Median and 99th percentile of the wall time per control step and scenario."""
        return step_time_summary(self.step_seconds)


def _checked_noise(output_noise, batch: int, horizon: int, n_y: int) -> np.ndarray | None:
    if output_noise is None:
        return None
    output_noise = np.asarray(output_noise, dtype=float)
    if output_noise.shape != (batch, horizon + 1, n_y):
        raise ValueError(f"output_noise: expected shape ({batch}, {horizon + 1}, {n_y}), got {output_noise.shape}")
    return output_noise


def _check_controllers(controllers: Sequence[Controller]) -> None:
    names = [c.name for c in controllers]
    if not controllers or len(set(names)) != len(names):
        raise ValueError(f"controllers: need at least one, with distinct names; got {names}")


def _timed_act(controller: Controller, observation: Observation, single: int, n_u: int) -> tuple[np.ndarray, float]:
    """The controller's inputs (single, n_u) and its seconds per scenario: its own account
    where it keeps one (``last_scenario_seconds``), else the call's wall time shared out."""
    controller.last_scenario_seconds = None
    started = time.perf_counter()
    inputs = np.asarray(controller.act(observation), dtype=float).reshape(single, n_u)
    elapsed = time.perf_counter() - started
    own = controller.last_scenario_seconds
    return inputs, own if own is not None else elapsed / single


class _HeldReadings:
    """The hold policy for lost readings (a non-finite y_k, a sensor's dropout: what
    :func:`closed_loop.simulation.measurement_faults` injects as NaN) in the batch loop: a
    controller that reads outputs applies its last input again, as
    ``learning.export.OutputFeedback``'s ``hold`` does, and never sees the lost reading:
    the history holds the last good reading in its place (the runtime instead leaves the
    reading out of its window).  The first reading of a loop is taken good (its fault is
    dropped): a loop starts on a checked sensor, and no controller has a reading to hold."""

    def __init__(self, controllers: Sequence[Controller], single: int, horizon: int):
        self.reads = np.repeat([c.reads_outputs for c in controllers], single)
        self.held = np.zeros((self.reads.size, horizon + 1), dtype=bool)

    def read(self, y: np.ndarray, exact: np.ndarray, k: int) -> None:
        """Replace the lost readings of y[:, k] (y: (batch, N+1, n_y)) in place."""
        lost = ~np.isfinite(y[:, k]).all(axis=1)
        if k == 0:
            y[lost, 0] = exact[lost]
            return
        y[lost, k] = y[lost, k - 1]
        self.held[:, k] = lost & self.reads

    def inputs(self, u_k: np.ndarray, previous_u: np.ndarray, k: int) -> np.ndarray:
        return np.where(self.held[:, k, None], previous_u, u_k)


def _act_all(controllers, parts, k: int, x, y, u, x0, w, seconds) -> np.ndarray:
    """Every controller's inputs at step k (batch, n_u), each seeing its part of the batch;
    its seconds per scenario go to ``seconds[index, k]``."""
    u_k = np.empty((x.shape[0], u.shape[2]))
    for index, (controller, part) in enumerate(zip(controllers, parts, strict=True)):
        knows = controller.knows
        observation = Observation(
            k=k,
            y=y[part, : k + 1],
            u=u[part, :k],
            x0=x0 if (knows.x0 or knows.state) else None,
            x=x[part, k].copy() if knows.state else None,
            w=w if knows.w else None,
        )
        u_k[part], seconds[index, k] = _timed_act(controller, observation, x0.shape[0], u.shape[2])
    return u_k


def simulate_controllers(
    model: PlantModel,
    controllers: Sequence[Controller],
    x0: np.ndarray,
    w: np.ndarray,
    *,
    horizon: int | None = None,
    dt: float | None = None,
    substeps: int | None = None,
    output_noise: np.ndarray | None = None,
    hold_lost_readings: bool = False,
) -> dict[str, ControllerResult]:
    """Every controller on the same batch (x0, w), one plant call per step for all.

    ``output_noise`` (B, N+1, n_y): added to each measurement y_k the controllers see
    (:func:`closed_loop.feedback.output_noise` draws it per scenario; with
    :func:`closed_loop.simulation.measurement_faults`, NaN where a reading is lost); the
    results' ``y`` are the measurements as seen, the costs the plant's own.  With
    ``hold_lost_readings``, a lost reading follows :class:`_HeldReadings`' policy (the
    results count the held steps); without it, it reaches the controllers as NaN (a
    runtime such as ``OutputFeedback`` applies its own policy)."""
    x0, w = batch_of_scenarios(model, x0, w)
    horizon = model.horizon if horizon is None else int(horizon)
    output_noise = _checked_noise(output_noise, x0.shape[0], horizon, model.n_y)
    if horizon < 1:
        raise ValueError(f"horizon: must be >= 1, got {horizon}")
    _check_controllers(controllers)
    single, count = x0.shape[0], len(controllers)
    plant = batch_plant(
        model, model.dt if dt is None else float(dt), model.substeps if substeps is None else int(substeps)
    )
    parts = [slice(i * single, (i + 1) * single) for i in range(count)]
    for controller in controllers:
        controller.start(model, horizon, single)
    batch = single * count
    w_all = np.tile(w, (count, 1))
    lower = np.asarray(model.input_lower, dtype=float)
    upper = np.asarray(model.input_upper, dtype=float)
    x = np.empty((batch, horizon + 1, model.n_x))
    u = np.empty((batch, horizon, model.n_u))
    y = np.empty((batch, horizon + 1, model.n_y))
    cost = np.zeros(batch)
    seconds = np.zeros((count, horizon, single))
    x[:, 0] = np.tile(x0, (count, 1))
    previous_u = np.broadcast_to(0.5 * (lower + upper), (batch, model.n_u))
    readings = _HeldReadings(controllers, single, horizon) if hold_lost_readings else None

    def measure(k: int) -> None:
        exact = plant.measure(x[:, k], previous_u, w_all)
        y[:, k] = exact
        if output_noise is not None:
            y[:, k] += np.tile(output_noise[:, k], (count, 1))
        if readings is not None:
            readings.read(y, exact, k)

    for k in range(horizon):
        measure(k)
        u[:, k] = np.clip(_act_all(controllers, parts, k, x, y, u, x0, w, seconds), lower, upper)
        if readings is not None:
            u[:, k] = readings.inputs(u[:, k], previous_u, k)
        x[:, k + 1] = plant.step(x[:, k], u[:, k], w_all)
        cost += plant.stage_cost(x[:, k + 1], u[:, k], w_all)
        previous_u = u[:, k]
    measure(horizon)
    left = np.any((x < model.lower_state_bounds) | (x > model.upper_state_bounds) | ~np.isfinite(x), axis=(1, 2))
    held = None if readings is None else readings.held[:, :horizon].sum(axis=1)  # y_N drives no input
    return {
        c.name: ControllerResult(
            c.name, c.knows, x[p], u[p], y[p], cost[p], left[p], seconds[i], None if held is None else held[p]
        )
        for i, (c, p) in enumerate(zip(controllers, parts, strict=True))
    }


def solve_open_loop(
    model: PlantModel, x0: np.ndarray, w: np.ndarray, *, horizon: int | None = None, **solver_options
) -> tuple[np.ndarray, np.ndarray]:
    """Open-loop optima (inputs (B, N, n_u), costs (B,)) of each (x0, w): what the
    ideal and nominal stores hold, for callers without a store (tests, small runs)."""
    solver = OcpSolver(model, horizon=horizon, **solver_options)
    solutions = [solver.solve(a, b) for a, b in zip(np.atleast_2d(x0), np.atleast_2d(w), strict=True)]
    return np.stack([s.u for s in solutions]), np.array([s.cost for s in solutions])
