"""A Dask worker preload (``distributed.worker.preload``) that makes the worker hang: it
solves the first :data:`CHUNKS_BEFORE_HANG` chunks it is given, then every later chunk
waits forever, as a hung worker would.  A run on such workers cannot finish, so a test
that waits for those chunks in the store and then kills the run interrupts it mid-campaign
every time, whatever the machine's speed."""

from __future__ import annotations

import threading

import tasks.solving

CHUNKS_BEFORE_HANG = 3

_solve_chunk = tasks.solving.solve_chunk
_started = 0
_lock = threading.Lock()


def _solve_chunk_then_hang(*args, **kwargs):
    global _started
    with _lock:
        _started += 1
        hang = _started > CHUNKS_BEFORE_HANG
    if hang:
        threading.Event().wait()  # until the test kills the worker
    return _solve_chunk(*args, **kwargs)


def dask_setup(worker) -> None:
    # The flow submits tasks.solving.solve_chunk by reference: the worker's unpickling
    # looks the name up in its own module, so it finds this wrapper.
    tasks.solving.solve_chunk = _solve_chunk_then_hang
