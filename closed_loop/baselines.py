"""Every controller of :mod:`closed_loop.controllers` on one batch of validation scenarios:
the comparison of issue 8, as a pure function of numbers.

:func:`run_baselines` runs, in one closed loop (:func:`closed_loop.controllers.simulate_controllers`):

* the *ideal replay* (the open-loop optimum of x0 under the true w; reproduces J*),
* the *nominal replay* (the optimum of x0 under w0; knows x0),
* the *nominal shrinking-horizon NMPC* with the measured state (w0, every K steps),
* the *certainty-equivalence output NMPC* (full-information estimate of state and w
  from the outputs so far, then the same NMPC),
* every window feedback given (the learned one, its clocked variant, the paper's
  nominal learner: fitted elsewhere, passed in as callables).

Every scenario's closed loop depends on that scenario only (the plant steps each row
on its own, an NMPC or estimator solves one scenario at a time from its own previous
plan), so running a validation cloud in chunks gives the same costs as one batch; the
wall time per step of a batched controller (replays, forests) is its call's time
divided by the batch, so that one depends on the chunk size.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from closed_loop.controllers import (
    CertaintyEquivalenceNmpc,
    Controller,
    ControllerResult,
    HorizonSolvers,
    Knowledge,
    OpenLoopReplay,
    PolicyFeedback,
    ShrinkingHorizonNmpc,
    WindowFeedback,
    simulate_controllers,
)
from closed_loop.estimation import FullInformationEstimator
from closed_loop.features import FeatureMap
from closed_loop.feedback import Feedback
from plants.model import PlantModel

IDEAL_REPLAY = "ideal replay"
REPLAY = "nominal replay"


@dataclass(frozen=True)
class NmpcSettings:
    """How both NMPCs run: re-solve period K, the estimator's output noise, the NLPs."""

    every: int = 10  # K, steps between re-solves
    sigma_y: float = 1e-3  # the estimator's assumed output noise (std)
    mode: str = "per_horizon"  # HorizonSolvers.MODES
    compile: bool = True  # compile the NLPs to C (cached on disk)

    def __post_init__(self) -> None:
        if int(self.every) != self.every or self.every < 1:
            raise ValueError(f"every (K): must be an integer >= 1, got {self.every!r}")
        if not self.sigma_y > 0:
            raise ValueError(f"sigma_y: must be > 0, got {self.sigma_y!r}")
        if self.mode not in HorizonSolvers.MODES:
            raise ValueError(f"mode: must be one of {', '.join(HorizonSolvers.MODES)}; got {self.mode!r}")

    @classmethod
    def among(cls, settings: dict) -> NmpcSettings:
        """The NMPCs' settings among a baselines stage's, which also hold the loop's own
        (its measurement noise and dropouts)."""
        names = {f.name for f in fields(cls)}
        return cls(**{key: value for key, value in settings.items() if key in names})

    def nmpc_names(self) -> tuple[str, str]:
        """Names of the nominal state NMPC and the CE output NMPC."""
        return f"nominal NMPC (state, K={self.every})", f"CE output NMPC (K={self.every})"


@dataclass(frozen=True)
class LearnedFeedback:
    """A learned feedback to run beside the baselines: a window feedback (see
    :class:`WindowFeedback`), or with ``feature_map`` a policy of that map's features
    (see :class:`PolicyFeedback`: an estimator's (x, w) estimate, or the oracle's)."""

    name: str
    feedback: Feedback
    M: int
    past_inputs: bool = False
    clock: bool = False
    feature_map: FeatureMap | None = None

    def controller(self) -> WindowFeedback | PolicyFeedback:
        if self.feature_map is not None and not self.feature_map.name.startswith("window"):
            return PolicyFeedback(self.name, self.feedback, self.feature_map)
        return WindowFeedback(self.name, self.feedback, self.M, past_inputs=self.past_inputs, clock=self.clock)


@dataclass(frozen=True)
class NmpcMachinery:
    """The NLPs and the estimator both NMPCs share, built once per process."""

    solvers: HorizonSolvers
    estimator: FullInformationEstimator
    build_seconds: float


def nmpc_machinery(
    model: PlantModel, horizon: int, settings: NmpcSettings, *, dt: float | None = None, substeps: int | None = None
) -> NmpcMachinery:
    """Build every NLP the NMPCs will solve (remaining horizons N, N - K, ...) before any
    closed loop runs, so that builds stay out of the on-line timing."""
    started = time.perf_counter()
    solvers = HorizonSolvers(model, horizon, mode=settings.mode, compile=settings.compile, dt=dt, substeps=substeps)
    for remaining in range(horizon, 0, -settings.every):
        solvers.solver(remaining)
    estimator = FullInformationEstimator(
        model, horizon, sigma_y=settings.sigma_y, compile=settings.compile, dt=dt, substeps=substeps
    )
    return NmpcMachinery(solvers, estimator, time.perf_counter() - started)


@dataclass
class BaselineRun:
    results: dict[str, ControllerResult]  # by controller name, in the order run
    failed_solves: dict[str, np.ndarray]  # NMPCs: (B,) failed OCP solves per scenario
    failed_estimates: dict[str, np.ndarray]  # CE NMPC: (B,) estimates IPOPT did not call converged

    def knows(self) -> dict[str, str]:
        return {name: result.knows.label() for name, result in self.results.items()}

    def step_times(self) -> dict[str, dict]:
        return {name: result.step_time() for name, result in self.results.items()}


def run_baselines(
    model: PlantModel,
    x0: np.ndarray,
    w: np.ndarray,
    ideal_inputs: np.ndarray,
    nominal_inputs: np.ndarray,
    feedbacks: Sequence[LearnedFeedback],
    settings: NmpcSettings = NmpcSettings(),
    *,
    horizon: int,
    dt: float | None = None,
    substeps: int | None = None,
    machinery: NmpcMachinery | None = None,
    output_noise: np.ndarray | None = None,
    with_nmpc: bool = True,
    output_feedback_only: bool = False,
    hold_lost_readings: bool = False,
) -> BaselineRun:
    """Every controller on the batch (x0, w) over ``horizon`` steps.

    ``ideal_inputs`` / ``nominal_inputs`` (B, N, n_u): the open-loop optima of each x0
    under the true w and under w0 (what the ideal and nominal stores hold).
    ``machinery``: the NLPs of :func:`nmpc_machinery` for these (model, horizon,
    settings, dt, substeps), to reuse them across batches.  ``output_noise`` (B, N+1,
    n_y): measurement noise every controller sees (``closed_loop.feedback.output_noise``).
    Without ``with_nmpc`` the NMPCs (minutes per scenario batch: they solve on line) are
    left out and nothing is built for them.  ``output_feedback_only``: only the
    controllers whose inputs depend on the readings (what faulty readings can change;
    not the replays, the state NMPC or the oracle).  ``hold_lost_readings``: a lost
    (non-finite) reading is held (``simulate_controllers``).
    """
    replays = [
        OpenLoopReplay(IDEAL_REPLAY, ideal_inputs, Knowledge(x0=True, w=True)),
        OpenLoopReplay(REPLAY, nominal_inputs, Knowledge(x0=True)),
    ]
    learned = [f.controller() for f in feedbacks]
    loop_options: dict[str, Any] = {
        "horizon": horizon,
        "dt": dt,
        "substeps": substeps,
        "output_noise": output_noise,
        "hold_lost_readings": hold_lost_readings,
    }
    if not with_nmpc:
        chosen: list[Controller] = [c for c in [*replays, *learned] if c.reads_outputs or not output_feedback_only]
        return BaselineRun(simulate_controllers(model, chosen, x0, w, **loop_options), {}, {})
    machinery = machinery or nmpc_machinery(model, horizon, settings, dt=dt, substeps=substeps)
    if machinery.solvers.horizon != horizon or machinery.estimator.horizon != horizon:
        raise ValueError(f"machinery: built for horizon {machinery.solvers.horizon}, not {horizon}")
    state_name, output_name = settings.nmpc_names()
    state_nmpc = ShrinkingHorizonNmpc(machinery.solvers, every=settings.every, name=state_name)
    output_nmpc = CertaintyEquivalenceNmpc(
        machinery.solvers, machinery.estimator, every=settings.every, name=output_name
    )
    every: list[Controller] = [*replays, state_nmpc, output_nmpc, *learned]
    chosen = [c for c in every if c.reads_outputs or not output_feedback_only]
    results = simulate_controllers(model, chosen, x0, w, **loop_options)
    nmpcs = [c for c in (state_nmpc, output_nmpc) if c in chosen]
    return BaselineRun(
        results=results,
        failed_solves={c.name: c.failed_solves_by_scenario.copy() for c in nmpcs},
        failed_estimates={output_nmpc.name: output_nmpc.failed_estimates_by_scenario.copy()}
        if output_nmpc in chosen
        else {},
    )
