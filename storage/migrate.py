"""Converting a layout-1 store (schema 3 and before) to layout 2 (one shard per work
unit, an index of finished units): ``mpc-factory migrate SOURCE TARGET``.

The source is only read.  Every chunk the source holds as done (no pending scenario) is
copied into a new store of the same campaign and chunk size, as its own work unit (data,
status, then its index entry), so a migration cut off resumes where it stopped when run
again, and the target's pending chunks are the source's.  The plan (x0, w, w_redraws)
of the target is drawn again from (seed, id): a source whose stored plan differs is
refused, since its trajectories would not belong to the target's scenarios.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from storage import schema
from storage.store import ChunkResults, TrajectoryStore, stored_array


def _cloud_applied(source: TrajectoryStore) -> np.ndarray | None:
    """A relabel store's cloud inputs (C, N, n_u), from its rows (cloud j at every switch
    time in turn): what creating the target needs, checked against the config's digest."""
    relabel = source.spec.relabelling
    if relabel is None:
        return None
    applied = np.asarray(stored_array(source.group(), "applied_u")[:])
    return applied[:: len(relabel.switch_times), : source.spec.grid.horizon]


def _chunk_results(source: TrajectoryStore, start: int, stop: int) -> ChunkResults:
    group, horizon = source.group(), source.spec.grid.horizon
    rows: dict[str, Any] = {
        name: np.asarray(stored_array(group, name)[start:stop]) for name in (*schema.RESULT_VARIABLES, "status")
    }
    rows["u"] = rows["u"][:, :horizon]
    return ChunkResults(**rows)


def _check_plan(source: TrajectoryStore, target: TrajectoryStore, start: int, stop: int) -> None:
    group, draws = source.group(), target.scenario_draws(start, stop)
    for name, drawn in (("x0", draws.x0), ("w", draws.w), ("w_redraws", draws.w_redraws)):
        if not np.array_equal(np.asarray(stored_array(group, name)[start:stop]), drawn):
            raise ValueError(
                f"source: {source.url} holds another {name} than (seed, id) draws for scenarios "
                f"{start}..{stop - 1}; nothing of them was copied"
            )


def migrate_store(
    source_url: str,
    target_url: str,
    source_options: dict | None = None,
    target_options: dict | None = None,
    fence=None,
) -> TrajectoryStore:
    """Copy the layout-1 store at ``source_url`` into a layout-2 store at ``target_url``
    (created, or resumed if an earlier migration of the same campaign was cut off).  A
    ``fence`` (:class:`storage.lease.Fence` of the target's lease) guards every write."""
    source = TrajectoryStore(source_url, source_options)
    if source.layout != 1:
        raise ValueError(f"source: {source.url} has store_layout {source.layout}; only layout 1 is migrated")
    target = TrajectoryStore.open_or_create(
        target_url, source.spec, source.chunk_size, target_options, applied=_cloud_applied(source)
    )
    if target.layout != schema.STORE_LAYOUT:
        raise ValueError(f"target: {target.url} is a layout-{target.layout} store; give a new URL")
    to_copy = source.done_chunks() & set(target.pending_chunks())
    for chunk in sorted(to_copy):
        start, stop = source.chunk_bounds(chunk)
        _check_plan(source, target, start, stop)
        target.write_chunk(chunk, _chunk_results(source, start, stop), fence)
    return target
