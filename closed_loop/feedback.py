"""What an output feedback is and sees: the feedback's signature, the warm-up policy before
M + 1 measurements exist, the window features at step k, and a batch of scenarios.

The controllers (:mod:`closed_loop.controllers`) and the closed-loop simulation
(:mod:`closed_loop.simulation`) both build on these."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from closed_loop.windows import latest_window, past_input_windows
from plants.model import PlantModel

Feedback = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Warmup:
    policy: Literal["pad", "constant", "sequence"] = "pad"
    value: tuple[float, ...] | None = None
    sequence: np.ndarray | None = None


def warmup_input(warmup: Warmup, k: int, batch: int, n_u: int) -> np.ndarray | None:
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


def window_features(
    y: np.ndarray, u: np.ndarray, k: int, M: int, past_inputs: bool, lower: np.ndarray, upper: np.ndarray
) -> np.ndarray:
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
        raise ValueError(f"x0, w: expected shapes (B, {model.n_x}) and (B, {model.n_w}), got {x0.shape}, {w.shape}")
    return x0, w


NOISE_STREAM = 1


def output_noise(sigma_y, seed: int, scenario_ids, horizon: int, n_y: int) -> np.ndarray:
    """Measurement noise of a cloud: (B, N+1, n_y), white and Gaussian with std ``sigma_y``
    (a scalar or one per output).  Scenario i's noise draws from
    ``default_rng(SeedSequence([seed, i, 1]))`` (the sampler's stream of a campaign with
    the same seed is ``[seed, i]``: the noise never repeats the draws of x0 and w), so it
    depends on (seed, i) only, never on the batch or the chunk the scenario is run in."""
    sigma = np.broadcast_to(np.asarray(sigma_y, dtype=float), (n_y,))
    if not np.all(np.isfinite(sigma)) or np.any(sigma < 0):
        raise ValueError(f"sigma_y: must be finite and >= 0, got {sigma_y!r}")
    ids = np.asarray(scenario_ids, dtype=np.int64).reshape(-1)
    noise = np.empty((ids.size, horizon + 1, n_y))
    for row, scenario in enumerate(ids):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(scenario), NOISE_STREAM]))
        noise[row] = rng.standard_normal((horizon + 1, n_y))
    return noise * sigma
