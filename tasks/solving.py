"""Solve one chunk of a campaign: draw, solve, write.  Plain Python, called by the
Prefect task of the generate flow and usable without Prefect.

A worker process keeps one :class:`~optimal_control.ocp.OcpSolver` per campaign config, so
the NLP is built (and compiled) once per process, never per scenario;
:func:`prepare_solver` builds it ahead of the first chunk, so that a worker can do it
while the flow is still writing the store's template.
"""

from __future__ import annotations

import json
import socket
import time
from functools import lru_cache

import numpy as np

from optimal_control.campaign import STORED, CampaignSpec
from optimal_control.ocp import OcpSolver
from plants.model import ModelImportFailed, ModelNotAvailable
from plants.sampling import draw_scenarios
from storage import schema
from storage.store import ChunkResults, TrajectoryStore


class PlantBuildFailed(RuntimeError):
    """The campaign's OCP cannot be built in this worker process: the plant's CasADi code
    fails there.  Every chunk would fail the same way, so the run stops at the first."""


@lru_cache(maxsize=4)
def _solver_for(spec_json: str) -> OcpSolver:
    spec = CampaignSpec.from_stored_json(spec_json)  # a store's config: imports only trusted models
    return OcpSolver(
        spec.plant,
        horizon=spec.horizon,
        dt=spec.dt,
        substeps=spec.substeps,
        ipopt_options=dict(spec.ipopt_options),
        nlp_solver=spec.nlp_solver,
        fatrop_options=dict(spec.fatrop_options),
        initial_guesses=tuple(spec.initial_guesses),
    )


def _solver_key(spec: CampaignSpec) -> str:
    """What the solver depends on: the campaign without its size, seed or relabel (every
    relabel round of a campaign shares the plain campaign's compiled solver)."""
    solver_fields = {
        "model",
        "horizon",
        "dt",
        "substeps",
        "w_sigma",
        "nominal_w",
        "ipopt_options",
        "nlp_solver",
        "fatrop_options",
        "initial_guesses",
    }
    # STORED: what a store names is data, never a reason to trust (and import) its model.
    return CampaignSpec.model_validate(spec.resolved().model_dump(include=solver_fields), context=STORED).to_json()


def prepare_solver(spec_json: str) -> float:
    """Build this process's solver for the campaign ``spec_json`` (imports, NLP, compiled
    library) before its first chunk; returns the seconds it took.  Solves nothing, so
    no result depends on it."""
    started = time.perf_counter()
    campaign = {name: value for name, value in json.loads(spec_json).items() if name != "relabel"}
    solver = _solver_for(_solver_key(CampaignSpec.model_validate(campaign)))
    solver.prepare()  # code generation, compile or cache load: what the first solve would do
    return time.perf_counter() - started


def built_solver(spec: CampaignSpec) -> OcpSolver:
    """This process's solver for ``spec``, built now; a plant whose OCP cannot be built
    raises :class:`PlantBuildFailed` with the plant's own message on one line.  A full
    disk (OSError) or a model this process cannot import (ModelNotAvailable) raises as
    itself, named by its own path."""
    try:
        solver = _solver_for(_solver_key(spec.resolved()))
        solver.prepare()
    except (OSError, MemoryError, ModelNotAvailable):
        raise
    except Exception as error:  # the plant's code: CasADi raises RuntimeError, a user's code anything
        message = " ".join(str(error).split())  # CasADi's messages span lines
        raise PlantBuildFailed(
            f"model {spec.model!r}: its OCP cannot be built on {socket.gethostname()} "
            f"({type(error).__name__}: {message}); fix the plant's code, then rerun to resume"
        ) from None
    return solver


def solve_scenarios(
    spec: CampaignSpec, scenario_ids: np.ndarray, relabel_inputs: tuple[np.ndarray, np.ndarray] | None = None
) -> ChunkResults:
    """Solve the scenarios ``scenario_ids`` of ``spec``.  A relabel campaign's
    ``relabel_inputs`` (the store's applied inputs and switch times of those scenarios):
    each keeps its first switch_time inputs fixed and starts from the applied ones."""
    spec = spec.resolved()
    solver = _solver_for(_solver_key(spec))
    draws = draw_scenarios(
        spec.plant, spec.seed, spec.draw_ids(scenario_ids), nominal_w=spec.nominal_w, w_sigma=spec.grid.w_sigma
    )
    relabel = spec.relabelling
    if relabel_inputs is None:
        solutions = [solver.solve(x0, w) for x0, w in zip(draws.x0, draws.w, strict=True)]
    elif relabel is None:
        raise ValueError("relabel_inputs: only for a relabel campaign")
    else:
        applied, switch = relabel_inputs
        guesses = relabel.starts == "continuation_and_guesses"
        solutions = [
            solver.solve(x0, w, fixed_inputs=u[:k], initial_inputs=u, guesses=guesses)
            for x0, w, u, k in zip(draws.x0, draws.w, applied, switch, strict=True)
        ]
    return ChunkResults(
        x=np.stack([s.x for s in solutions]),
        u=np.stack([s.u for s in solutions]),
        y=np.stack([s.y for s in solutions]),
        cost=np.array([s.cost for s in solutions]),
        status=np.array([schema.STATUS_BY_OUTCOME[s.outcome] for s in solutions], dtype=np.int8),
        iterations=np.array([s.iterations for s in solutions], dtype=np.int32),
        solve_time=np.array([s.solve_time for s in solutions]),
        attempts=np.array([s.attempts for s in solutions], dtype=np.int8),
        ipopt_status=np.array([schema.ipopt_status_code(s.return_status) for s in solutions], dtype=np.int8),
        start=np.array([s.start for s in solutions], dtype=np.int8),
        start_cost_spread=np.array([s.start_cost_spread for s in solutions]),
        draws=draws,  # the store writes them with the results: drawn once per scenario
    )


#: Store handles of the fenced runs this worker process wrote for, by (URL, lease token).
_RUN_STORES: dict[tuple[str, str], TrajectoryStore] = {}


def _store_of_run(store_url: str, storage_options: dict | None, fence) -> TrajectoryStore:
    """The store's handle, opened once per worker process for a fenced run (the run holds
    the store's lease, so the store cannot be replaced under it: the lease's token keys
    the handle), anew for each unfenced chunk.  Opening costs milliseconds (two metadata
    reads, the config's validation): as much as several tiny solves."""
    if fence is None:
        return TrajectoryStore(store_url, storage_options)
    key = (store_url, fence.token)
    if key not in _RUN_STORES:
        while len(_RUN_STORES) >= 4:  # a long-lived worker serves many runs
            _RUN_STORES.pop(next(iter(_RUN_STORES)))
        _RUN_STORES[key] = TrajectoryStore(store_url, storage_options)
    return _RUN_STORES[key]


def solve_chunk(store_url: str, chunk_index: int, storage_options: dict | None = None, fence=None) -> dict:
    """Solve and write chunk ``chunk_index``; returns a small summary, never arrays.  A
    ``fence`` (:class:`storage.lease.Fence`) is checked before the solve and before each
    write: a writer that lost the store's lease stops with ``LeaseLost``."""
    started = time.perf_counter()
    if fence is not None:
        fence.check(f"solving chunk {chunk_index}")
    store = _store_of_run(store_url, storage_options, fence)
    start, stop = store.chunk_bounds(chunk_index)
    try:
        built_solver(store.spec)
    except (PlantBuildFailed, ModelImportFailed):  # not an untrusted or unknown model: nothing written then
        store.mark_not_attempted(chunk_index, fence)  # counts as failed, not pending; a resume retries it
        raise
    results = solve_scenarios(store.spec, np.arange(start, stop), store.relabel_inputs(start, stop))
    store.write_chunk(chunk_index, results, fence)
    return {
        "chunk": chunk_index,
        "scenarios": stop - start,
        "solved": int(schema.solved_mask(results.status).sum()),
        "solved_on_fallback": int(np.sum(results.status == schema.SOLVED_ON_FALLBACK)),
        "failed": int(np.sum(results.status == schema.FAILED)),
        "solve_time": float(np.nansum(results.solve_time)),
        "wall_time": time.perf_counter() - started,
    }
