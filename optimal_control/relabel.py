"""Relabels: the OCP solved from the states a controller visits (on-policy data).

A controller ran in closed loop on a cloud of (x0, w) and applied u_0 ... u_(N-1).  For
each switch time k of a schedule, the OCP from the same x0 with u_0 ... u_(k-1) fixed
to the applied inputs passes exactly through the state the controller reached at k,
and is optimal from there on (``OcpSolver.solve(..., fixed_inputs=...)``): the label
of what the controller should have done at the states it actually visits.  Its first
start is the controller's own continuation (``initial_inputs``: all N applied
inputs), then the campaign's guesses; the lowest cost wins, so a relabel of a
controller that was optimal reproduces its inputs.

Rows are ordered cloud scenario first, switch time second: row ``j * len(times) + i``
is cloud scenario j relabelled at ``times[i]``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np


def switch_schedule(horizon: int, stride: int, first: int | None = None) -> list[int]:
    """Switch times ``first, first + stride, ...`` below the horizon (``first`` defaults
    to ``stride``): every one a state the controller reached by itself."""
    if not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"switch_stride: must be an integer >= 1, got {stride!r}")
    first = stride if first is None else first
    if not isinstance(first, (int, np.integer)) or not 1 <= first < horizon:
        raise ValueError(f"first switch: must be an integer in [1, N - 1 = {horizon - 1}], got {first!r}")
    return list(range(int(first), int(horizon), int(stride)))


def applied_digest(applied: np.ndarray) -> str:
    """SHA-256 of a cloud's applied inputs (float64, C order): what a relabel store
    records, so that resuming it with another controller's inputs is refused."""
    data = np.ascontiguousarray(np.asarray(applied, dtype="<f8"))
    header = f"{data.shape}".encode()
    return hashlib.sha256(header + data.tobytes()).hexdigest()


@dataclass(frozen=True)
class RelabelRows:
    source: np.ndarray  # (R,) cloud scenario of each row
    switch_time: np.ndarray  # (R,) k: inputs before k are the controller's
    applied: np.ndarray  # (R, N, n_u) the inputs the controller applied; the first k are fixed


def relabel_rows(applied: np.ndarray, switch_times) -> RelabelRows:
    """The relabel rows of a cloud's applied inputs ``(C, N, n_u)`` at ``switch_times``."""
    applied = np.asarray(applied, dtype=float)
    if applied.ndim != 3:
        raise ValueError(f"applied: expected (scenarios, N, n_u), got shape {applied.shape}")
    times = np.asarray(switch_times, dtype=np.int64)
    horizon = applied.shape[1]
    if times.size == 0 or np.any(times < 1) or np.any(times >= horizon) or np.any(np.diff(times) <= 0):
        raise ValueError(f"switch_times: strictly increasing, each in [1, N - 1 = {horizon - 1}], got {times.tolist()}")
    source = np.repeat(np.arange(applied.shape[0]), times.size)
    switch = np.tile(times, applied.shape[0])
    return RelabelRows(source=source, switch_time=switch, applied=applied[source])
