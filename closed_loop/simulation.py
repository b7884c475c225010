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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from closed_loop.controllers import WindowFeedback, simulate_controllers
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
