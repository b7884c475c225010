"""Closed-loop simulation of an output feedback on a batch of (x0, w).

The feedback maps a batch of windows (B, (M+1) n_y) to a batch of inputs (B, n_u);
it is called once per time step for the whole batch and never sees w.  The plant is
the same discretization as the NLP's (plants.discretization).

Before M + 1 measurements exist (k < M) there is no full window.  The policy is
configurable (:class:`Warmup`):

* ``pad`` (default): the window is completed with copies of the first measurement
  y_0, as if the plant had sat at y_0 before t = 0, and the feedback is applied.  It
  needs nothing the controller would not have on a real plant.
* ``constant``: a fixed input (``value``, e.g. u_max) until k = M.
* ``sequence``: a given open-loop input per scenario for k < M (e.g. the nominal
  open-loop optimum from x0), shape (B, M, n_u) or (M, n_u).

Faulty sensors (:class:`MeasurementFaults`: dropouts and spikes, drawn per scenario from
(seed, scenario id)) are injected by :func:`measurement_faults`, an ``output_noise`` any
closed loop of :func:`closed_loop.controllers.simulate_controllers` takes;
:func:`simulate_runtime_under_faults` runs a step-by-step runtime (an exported
controller's ``OutputFeedback``) through them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from closed_loop.controllers import Controller, Knowledge, WindowFeedback, simulate_controllers
from closed_loop.feedback import Feedback, Warmup, batch_of_scenarios
from plants.model import PlantModel


@dataclass
class ClosedLoopResult:
    x: np.ndarray  # (B, N+1, n_x)
    u: np.ndarray  # (B, N, n_u)
    y: np.ndarray  # (B, N+1, n_y)
    cost: np.ndarray  # (B,)
    left_validity: np.ndarray  # (B,) bool: a state left the model's validity bounds


def simulate_closed_loop(
    model: PlantModel,
    feedback: Feedback,
    x0: np.ndarray,
    w: np.ndarray,
    *,
    M: int,
    horizon: int | None = None,
    dt: float | None = None,
    substeps: int | None = None,
    warmup: Warmup = Warmup(),
    past_inputs: bool = False,
) -> ClosedLoopResult:
    """Simulate ``feedback`` on every (x0, w) of the batch for ``horizon`` steps.

    With ``past_inputs`` the feedback's features are the output window followed by the
    M inputs applied before k (as ``derive_training_set(..., past_inputs=True)``);
    inputs from before t = 0 are taken as the middle of U.
    """
    return simulate_closed_loops(
        model, [feedback], x0, w, M=M, horizon=horizon, dt=dt, substeps=substeps, warmup=warmup, past_inputs=past_inputs
    )[0]


def simulate_closed_loops(
    model: PlantModel,
    feedbacks: Sequence[Feedback],
    x0: np.ndarray,
    w: np.ndarray,
    *,
    M: int,
    horizon: int | None = None,
    dt: float | None = None,
    substeps: int | None = None,
    warmup: Warmup = Warmup(),
    past_inputs: bool = False,
) -> list[ClosedLoopResult]:
    """:func:`simulate_closed_loop` of each feedback on the same batch, as one batch.

    The plant advances the copies of the batch, one per feedback, in one call per
    step (each scenario's arithmetic is that of its own simulation, so every result
    equals the one-feedback simulation's); each feedback still sees only its own
    windows.  It is :func:`closed_loop.controllers.simulate_controllers` of one
    :class:`~closed_loop.controllers.WindowFeedback` per feedback.
    """
    x0, w = batch_of_scenarios(model, x0, w)
    horizon = model.horizon if horizon is None else int(horizon)
    if M < 0:
        raise ValueError(f"M: must be >= 0, got {M}")
    if not feedbacks:
        raise ValueError("feedbacks: need at least one feedback")
    single = x0.shape[0]
    if warmup.policy == "sequence":
        shape = np.shape(warmup.sequence) if warmup.sequence is not None else None
        if shape not in ((M, model.n_u), (single, M, model.n_u)):
            raise ValueError(
                f"warmup.sequence: expected ({M}, {model.n_u}) or ({single}, {M}, {model.n_u}), got {shape}"
            )
    controllers = [
        WindowFeedback(f"feedback {index}", feedback, M, past_inputs=past_inputs, warmup=warmup)
        for index, feedback in enumerate(feedbacks)
    ]
    runs = simulate_controllers(model, controllers, x0, w, horizon=horizon, dt=dt, substeps=substeps)
    return [
        ClosedLoopResult(x=run.x, u=run.u, y=run.y, cost=run.cost, left_validity=run.left_validity)
        for run in runs.values()
    ]


#: The stream of a scenario's measurement faults: ``SeedSequence([seed, i, FAULT_STREAM])``
#: (the sampler's is ``[seed, i]``, the output noise's ``[seed, i, 1]``).
FAULT_STREAM = 2


@dataclass(frozen=True)
class MeasurementFaults:
    """Faulty readings of a sensor: each reading is independently lost (``dropout_rate``:
    read as NaN) or spiked (``spike_rate``: ``spike_size`` times a random sign added to
    each output), at rates in [0, 1] whose sum is at most 1."""

    dropout_rate: float = 0.0
    spike_rate: float = 0.0
    spike_size: float = 1e3

    def __post_init__(self) -> None:
        for name in ("dropout_rate", "spike_rate"):
            value = getattr(self, name)
            if not (np.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"{name}: must be in [0, 1], got {value!r}")
        if self.dropout_rate + self.spike_rate > 1.0:
            raise ValueError(f"dropout_rate + spike_rate: must be <= 1, got {self.dropout_rate + self.spike_rate}")
        if not (np.isfinite(self.spike_size) and self.spike_size >= 0):
            raise ValueError(f"spike_size: must be finite and >= 0, got {self.spike_size!r}")


def measurement_faults(faults: MeasurementFaults, seed: int, scenario_ids, horizon: int, n_y: int) -> np.ndarray:
    """What the faults add to the readings y_0..y_N of each scenario: (B, N+1, n_y), NaN
    where a reading is lost, +-spike_size where it is spiked, 0 elsewhere.  Scenario i's
    faults draw from ``default_rng(SeedSequence([seed, i, FAULT_STREAM]))``: a pure
    function of (seed, i), never of the batch.  It is an ``output_noise`` of
    :func:`closed_loop.controllers.simulate_controllers` (the faults with noise: their sum)."""
    ids = np.asarray(scenario_ids, dtype=np.int64).reshape(-1)
    added = np.zeros((ids.size, horizon + 1, n_y))
    for row, scenario in enumerate(ids):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(scenario), FAULT_STREAM]))
        draw = rng.random(horizon + 1)
        signs = rng.choice((-1.0, 1.0), size=(horizon + 1, n_y))
        spiked = (draw >= faults.dropout_rate) & (draw < faults.dropout_rate + faults.spike_rate)
        added[row][spiked] = faults.spike_size * signs[spiked]
        added[row][draw < faults.dropout_rate] = np.nan
    return added


class RuntimeFeedback(Controller):
    """Step-by-step runtimes (objects with ``reset()`` and ``step(y) -> u``, such as
    ``learning.export.OutputFeedback``), one per scenario of the batch, as a controller of
    :func:`closed_loop.controllers.simulate_controllers`: each sees its own scenario's
    latest reading, faults included, exactly as on a plant."""

    def __init__(self, name: str, make_runtime: Callable[[], object]):
        self.name, self.knows, self.make_runtime = name, Knowledge(), make_runtime

    def start(self, model, horizon, batch):
        self.runtimes = [self.make_runtime() for _ in range(batch)]
        for runtime in self.runtimes:
            runtime.reset()

    def act(self, observation):
        latest = observation.y[:, observation.k]
        return np.stack([runtime.step(y) for runtime, y in zip(self.runtimes, latest, strict=True)])


def simulate_runtime_under_faults(
    model: PlantModel,
    make_runtime: Callable[[], object],
    x0: np.ndarray,
    w: np.ndarray,
    *,
    seed: int,
    scenario_ids,
    faults: MeasurementFaults,
    horizon: int | None = None,
) -> ClosedLoopResult:
    """A runtime's closed loop on (x0, w) with the faults of (seed, scenario id) in its
    readings (``y`` of the result: the readings as seen); the cost is the plant's own."""
    x0, w = batch_of_scenarios(model, x0, w)
    horizon = model.horizon if horizon is None else int(horizon)
    ids = np.asarray(scenario_ids, dtype=np.int64).reshape(-1)
    if ids.size != x0.shape[0]:
        raise ValueError(f"scenario_ids: need one per scenario ({x0.shape[0]}), got {ids.size}")
    added = measurement_faults(faults, seed, ids, horizon, model.n_y)
    run = simulate_controllers(
        model, [RuntimeFeedback("runtime", make_runtime)], x0, w, horizon=horizon, output_noise=added
    )["runtime"]
    return ClosedLoopResult(x=run.x, u=run.u, y=run.y, cost=run.cost, left_validity=run.left_validity)
