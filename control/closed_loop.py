"""Closed-loop simulation of an output feedback on a batch of (x0, w).

The feedback maps a batch of windows (B, (M+1) n_y) to a batch of inputs (B, n_u);
it is called once per time step for the whole batch and never sees w.  The plant is
the same discretization as the NLP's (control.discretization).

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

from dataclasses import dataclass
from collections.abc import Sequence
from typing import Callable, Literal

import numpy as np

from control.model import PlantModel
from control.windows import latest_window, past_input_windows

Feedback = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Warmup:
    policy: Literal["pad", "constant", "sequence"] = "pad"
    value: tuple[float, ...] | None = None
    sequence: np.ndarray | None = None


@dataclass
class ClosedLoopResult:
    x: np.ndarray  # (B, N+1, n_x)
    u: np.ndarray  # (B, N, n_u)
    y: np.ndarray  # (B, N+1, n_y)
    cost: np.ndarray  # (B,)
    left_validity: np.ndarray  # (B,) bool: a state left the model's validity bounds


def _warmup_input(warmup: Warmup, k: int, batch: int, n_u: int) -> np.ndarray | None:
    if warmup.policy == "pad":
        return None
    if warmup.policy == "constant":
        if warmup.value is None or len(warmup.value) != n_u:
            raise ValueError(f"warmup.value: need {n_u} input values for the constant policy")
        return np.broadcast_to(np.asarray(warmup.value, dtype=float), (batch, n_u))
    if warmup.policy == "sequence":
        seq = np.asarray(warmup.sequence, dtype=float)
        if seq.ndim == 2:
            seq = np.broadcast_to(seq, (batch, *seq.shape))
        return seq[:, k]
    raise ValueError(f"warmup.policy: must be one of pad, constant, sequence; got {warmup.policy!r}")


def window_features(y: np.ndarray, u: np.ndarray, k: int, M: int, past_inputs: bool,
                    lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The feedback's features at step k from the outputs y[:, :k+1] and inputs u[:, :k]
    (the arrays may be longer; later entries are not read): the latest output window,
    padded with y_0 before k = M, then with ``past_inputs`` the M inputs before k
    (inputs from before t = 0 taken as the middle of U)."""
    batch = y.shape[0]
    if k >= M:
        history = y[:, k - M : k + 1]
    else:
        padding = np.repeat(y[:, :1], M - k, axis=1)
        history = np.concatenate([padding, y[:, : k + 1]], axis=1)
    features = latest_window(history, M)
    if past_inputs:
        missing = max(M - k, 0)
        earlier = np.concatenate(
            [np.broadcast_to(0.5 * (lower + upper), (batch, missing, u.shape[2])), u[:, k - M + missing : k]],
            axis=1,
        )
        features = np.concatenate([features, past_input_windows(earlier, M)[:, -1]], axis=1)
    return features


def batch_of_scenarios(model: PlantModel, x0, w) -> tuple[np.ndarray, np.ndarray]:
    """x0 (B, n_x) and w (B, n_w) as float arrays, a single scenario promoted to B = 1."""
    x0 = np.atleast_2d(np.asarray(x0, dtype=float))
    w = np.atleast_2d(np.asarray(w, dtype=float))
    if x0.shape != (x0.shape[0], model.n_x) or w.shape != (x0.shape[0], model.n_w):
        raise ValueError(
            f"x0, w: expected shapes (B, {model.n_x}) and (B, {model.n_w}), got {x0.shape}, {w.shape}")
    return x0, w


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
    return simulate_closed_loops(model, [feedback], x0, w, M=M, horizon=horizon, dt=dt, substeps=substeps,
                                 warmup=warmup, past_inputs=past_inputs)[0]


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
    windows.  It is :func:`control.controllers.simulate_controllers` of one
    :class:`~control.controllers.WindowFeedback` per feedback.
    """
    x0, w = batch_of_scenarios(model, x0, w)
    horizon = model.horizon if horizon is None else int(horizon)
    if M < 0:
        raise ValueError(f"M: must be >= 0, got {M}")
    if not feedbacks:
        raise ValueError("feedbacks: need at least one feedback")
    single = x0.shape[0]
    if warmup.policy == "sequence":
        shape = np.shape(warmup.sequence)
        if shape not in ((M, model.n_u), (single, M, model.n_u)):
            raise ValueError(
                f"warmup.sequence: expected ({M}, {model.n_u}) or ({single}, {M}, {model.n_u}), got {shape}"
            )
    # One closed loop in the project: each feedback is the paper's window controller of
    # control.controllers (imported here: that module builds on this one's windows).
    from control.controllers import WindowFeedback, simulate_controllers

    controllers = [WindowFeedback(f"feedback {index}", feedback, M, past_inputs=past_inputs, warmup=warmup)
                   for index, feedback in enumerate(feedbacks)]
    runs = simulate_controllers(model, controllers, x0, w, horizon=horizon, dt=dt, substeps=substeps)
    return [ClosedLoopResult(x=run.x, u=run.u, y=run.y, cost=run.cost, left_validity=run.left_validity)
            for run in runs.values()]
