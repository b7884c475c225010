"""The measurement window of the paper, shared by training and by the controller.

For a time k >= M the window is ``[y_k, y_{k-1}, ..., y_{k-M}]`` flattened over
outputs: feature ``j * n_y + o`` is output ``o`` at lag ``j``.
"""

from __future__ import annotations

import numpy as np


def window_feature_names(output_names, M: int) -> list[str]:
    return [f"{name}[k-{lag}]" if lag else f"{name}[k]" for lag in range(M + 1) for name in output_names]


def output_windows(y: np.ndarray, M: int) -> np.ndarray:
    """All windows of a batch of output histories.

    ``y`` is (batch, T, n_y); the result is (batch, T - M, (M+1) n_y), whose entry
    ``[b, i]`` is the window ending at time ``k = M + i``.  No copy per sample: the
    windows are a strided view, reordered so the newest output comes first.
    """
    y = np.asarray(y, dtype=float)
    if y.ndim != 3:
        raise ValueError(f"y: expected (batch, time, output), got shape {y.shape}")
    if isinstance(M, (bool, np.bool_)) or not isinstance(M, (int, np.integer)) or M < 0:
        raise ValueError(f"M: must be an integer >= 0, got {M!r}")  # a bool is an int to Python
    batch, length, n_y = y.shape
    if length < M + 1:
        raise ValueError(f"y: need at least M + 1 = {M + 1} times, got {length}")
    view = np.lib.stride_tricks.sliding_window_view(y, M + 1, axis=1)  # (b, T-M, n_y, M+1)
    newest_first = view[..., ::-1]
    return np.ascontiguousarray(np.swapaxes(newest_first, 2, 3)).reshape(batch, length - M, (M + 1) * n_y)


def latest_window(y_history: np.ndarray, M: int) -> np.ndarray:
    """The window ending at the last time of ``y_history`` (batch, T >= M+1, n_y)."""
    return output_windows(y_history[:, -(M + 1) :], M)[:, 0]


def past_input_windows(u: np.ndarray, M: int) -> np.ndarray:
    """Windows of the M inputs applied before each time, newest first.

    ``u`` is (batch, L, n_u) holding u_0 .. u_{L-1}; the result is
    (batch, L - M + 1, M n_u) whose entry ``[b, i]`` is ``[u_{k-1}, ..., u_{k-M}]`` for
    ``k = M + i`` (feature ``j * n_u + c`` is input ``c`` at lag ``j + 1``).
    """
    u = np.asarray(u, dtype=float)
    batch, length, n_u = u.shape
    if M == 0:
        return np.zeros((batch, length + 1, 0))
    view = np.lib.stride_tricks.sliding_window_view(u, M, axis=1)[..., ::-1]  # (b, L-M+1, n_u, M)
    return np.ascontiguousarray(np.swapaxes(view, 2, 3)).reshape(batch, length - M + 1, M * n_u)


def past_input_feature_names(input_names, M: int) -> list[str]:
    return [f"{name}[k-{lag}]" for lag in range(1, M + 1) for name in input_names]


def append_clock(features: np.ndarray, k) -> np.ndarray:
    """Features followed by the time index k as one more column (``k`` a scalar, the
    closed loop's step, or one per sample, the training set's): the learned feedback
    that knows its clock sees the same column in training and on line."""
    features = np.asarray(features, dtype=float)
    clock = np.broadcast_to(np.asarray(k, dtype=float).reshape(-1, 1), (features.shape[0], 1))
    return np.concatenate([features, clock], axis=1)
