"""Integrity of a campaign store: what ``mpc-factory check URL`` reports.

Everything is read, chunk by chunk, so a damaged chunk file is named; solved scenarios
must hold finite data that respects the model's bounds and starts at its sampled x0;
and a sample of solved scenarios is re-simulated from its stored inputs with an
independent integrator (scipy's Radau, tight tolerances, on the model's own dynamics),
which must reproduce the stored states and cost.  Pending chunks and chunks written
in part are reported (a resume solves them) but are not errors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import zarr
from scipy.integrate import solve_ivp

from plants.model import ModelNotAvailable, PlantModel
from storage import schema
from storage.store import TrajectoryStore, stored_array

CHUNKED_VARIABLES = ("x", "u", "y", "x0", "w", "cost", "status", "iterations", "solve_time")


@dataclass(frozen=True)
class Finding:
    severity: str  # "error" (exit code 1) or "note"
    what: str
    detail: str


@dataclass
class Resimulation:
    scenario: int
    state_error: float  # max |x_radau - x_stored| / (1 + max |x_stored|)
    cost_error: float  # |J_radau - J_stored| / (1 + |J_stored|)


@dataclass
class IntegrityReport:
    url: str
    schema_version: object
    campaign_config: str
    counts: dict[str, int]
    n_chunks: int
    pending_chunks: list[int] = field(default_factory=list)
    partial_chunks: list[int] = field(default_factory=list)
    findings: list[Finding] = field(default_factory=list)
    resimulated: list[Resimulation] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not any(f.severity == "error" for f in self.findings)

    def error(self, what: str, detail: str) -> None:
        self.findings.append(Finding("error", what, detail))

    def note(self, what: str, detail: str) -> None:
        self.findings.append(Finding("note", what, detail))


def _ids(values) -> str:
    values = [int(v) for v in values]
    shown = ", ".join(map(str, values[:10]))
    return shown + (f" and {len(values) - 10} more" if len(values) > 10 else "")


def _read_chunks(store: TrajectoryStore, report: IntegrityReport) -> dict[str, np.ndarray] | None:
    """Every chunked variable in full, reading chunk by chunk so a bad file is named."""
    group = zarr.open_group(store.url, mode="r", storage_options=store.storage_options)
    data, unreadable = {}, False
    for name in CHUNKED_VARIABLES:
        array = stored_array(group, name)
        parts = []
        for chunk in range(store.n_chunks):
            start, stop = store.chunk_bounds(chunk)
            try:
                parts.append(np.asarray(array[start:stop]))
            except Exception as error:  # a truncated or garbled chunk file: any decode error
                unreadable = True
                report.error(
                    "unreadable chunk",
                    f"{name}, chunk {chunk} (scenarios {start}..{stop - 1}): {type(error).__name__}: {error}",
                )
        if len(parts) == store.n_chunks:
            data[name] = np.concatenate(parts)
    return None if unreadable else data


def _rhs_functions(plant: PlantModel):
    x, u, w = (ca.SX.sym(n, k) for n, k in (("x", plant.n_x), ("u", plant.n_u), ("w", plant.n_w)))
    f = plant.dynamics(x, u, w)
    rhs = ca.Function("f", [x, u, w], [f])
    jac = ca.Function("df_dx", [x, u, w], [ca.jacobian(f, x)])
    cost = ca.Function("l", [x, u, w], [plant.stage_cost(x, u, w)])
    return rhs, jac, cost


def resimulate(plant: PlantModel, x0, u, w, dt: float, rtol: float = 1e-10, atol: float = 1e-12):
    """States and cost of one scenario under its stored inputs, integrated with Radau
    period by period (piecewise-constant inputs); independent of the campaign's RK4."""
    rhs, jac, cost = _rhs_functions(plant)
    x = np.empty((u.shape[0] + 1, plant.n_x))
    x[0] = x0
    total = 0.0
    for k, u_k in enumerate(u):
        solution = solve_ivp(
            lambda _t, z, u_k=u_k: np.asarray(rhs(z, u_k, w)).ravel(),
            (0.0, dt),
            x[k],
            method="Radau",
            rtol=rtol,
            atol=atol,
            jac=lambda _t, z, u_k=u_k: np.asarray(jac(z, u_k, w)),
        )
        if not solution.success:
            raise RuntimeError(f"Radau failed at step {k}: {solution.message}")
        x[k + 1] = solution.y[:, -1]
        total += float(cost(x[k + 1], u_k, w))
    return x, total


def check_store(
    url: str, storage_options: dict | None = None, *, sample: int = 8, seed: int = 0, tolerance: float = 1e-3
) -> IntegrityReport:
    """The integrity report of the store at ``url`` (see the module docstring).

    ``tolerance`` bounds the relative state and cost errors of the re-simulation: the
    campaign's own discretization error (proven per model) must sit well below it.
    """
    store = TrajectoryStore(url, storage_options)
    report = IntegrityReport(
        url=store.url,
        schema_version=store.attrs.get("schema_version"),
        campaign_config=str(store.attrs["campaign_config"]),
        counts={},
        n_chunks=store.n_chunks,
    )
    _check_schema_version(report)
    data = _read_chunks(store, report)
    if data is None:
        return report
    _check_status(store, data, report)
    checkable = _check_solved_data(data, report)
    try:
        plant = store.spec.plant
    except ModelNotAvailable as error:
        report.note("model checks skipped", str(error))
        return report
    _check_input_bounds(plant, data, checkable, report)
    dt = float(store.spec.grid.dt)
    report.resimulated = [
        _resimulated(plant, data, int(scenario), dt) for scenario in _resimulation_sample(checkable, sample, seed)
    ]
    off = [r for r in report.resimulated if max(r.state_error, r.cost_error) > tolerance]
    if off:
        report.error(
            "re-simulation",
            "stored states or cost differ from an independent Radau integration "
            f"of the stored inputs by more than {tolerance:g} (relative) in scenarios "
            f"{_ids(r.scenario for r in off)}",
        )
    return report


def _check_schema_version(report: IntegrityReport) -> None:
    version = report.schema_version
    if isinstance(version, int) and 1 <= version < schema.SCHEMA_VERSION:
        report.note(
            "schema version",
            f"store has schema {version}, this version writes "
            f"{schema.SCHEMA_VERSION}: readable, not resumable by this version",
        )
    elif version != schema.SCHEMA_VERSION:
        report.error("schema version", f"store has {version!r}, this version knows 1..{schema.SCHEMA_VERSION}")


def _check_status(store: TrajectoryStore, data: dict[str, np.ndarray], report: IntegrityReport) -> None:
    """Counts, unknown codes, and the chunks a resume would solve: pending ones and those
    written without their status mark."""
    status = data["status"]
    report.counts = {meaning: int(np.sum(status == code)) for code, meaning in enumerate(schema.STATUS_MEANINGS)}
    unknown = ~np.isin(status, np.arange(len(schema.STATUS_MEANINGS)))
    if unknown.any():
        report.error(
            "unknown status",
            f"codes {sorted(set(status[unknown].tolist()))} in scenarios {_ids(np.flatnonzero(unknown))}",
        )
    pending = status == schema.PENDING
    written = np.isfinite(data["x"]).any(axis=(1, 2)) | np.isfinite(data["cost"])
    committed = _committed_chunks(store, status, report)
    for chunk in range(store.n_chunks):
        part = slice(*store.chunk_bounds(chunk))
        if chunk in committed:
            continue
        if pending[part].all() and not written[part].any():
            report.pending_chunks.append(chunk)
        else:
            report.partial_chunks.append(chunk)
    if report.pending_chunks:
        report.note("pending chunks", f"{_ids(report.pending_chunks)}: a resume solves them")
    if report.partial_chunks:
        report.note(
            "partially written chunks",
            f"{_ids(report.partial_chunks)}: data without its "
            "commit mark (status, or the work-unit index: an interrupted write); a resume solves them again",
        )


def _committed_chunks(store: TrajectoryStore, status: np.ndarray, report: IntegrityReport) -> set[int]:
    """Chunks whose commit mark is in: layout 1's status without a pending scenario; layout
    2's index entry, which must agree with the chunk's status counts."""
    if store.layout == 1:
        return {c for c in range(store.n_chunks) if not np.any(status[slice(*store.chunk_bounds(c))] == schema.PENDING)}
    committed = store.done_chunks()
    index = np.asarray(stored_array(store.group(), schema.WORK_UNIT_INDEX)[...])
    codes = (schema.SOLVED, schema.SOLVED_ON_FALLBACK, schema.FAILED)
    disagree = [
        chunk
        for chunk in sorted(committed)
        if index[chunk].tolist() != [int(np.sum(status[slice(*store.chunk_bounds(chunk))] == c)) for c in codes]
    ]
    if disagree:
        report.error(
            "work-unit index",
            f"the index's counts of chunks {_ids(disagree)} differ from their status (a tampered or torn write)",
        )
    return committed


def _check_solved_data(data: dict[str, np.ndarray], report: IntegrityReport) -> np.ndarray:
    """Solved scenarios must hold finite data, no input after the horizon, and start at
    their x0; returns the solved scenarios with finite data (the ones the model checks take)."""
    solved = schema.solved_mask(data["status"])
    finite = (
        np.isfinite(data["x"]).all(axis=(1, 2))
        & np.isfinite(data["u"][:, :-1]).all(axis=(1, 2))
        & np.isfinite(data["y"]).all(axis=(1, 2))
        & np.isfinite(data["cost"])
    )
    bad = solved & ~finite
    if bad.any():
        report.error(
            "non-finite solved data", f"NaN or inf in x, u, y or cost of solved scenarios {_ids(np.flatnonzero(bad))}"
        )
    if (~np.isnan(data["u"][:, -1])).any():
        report.error("input after the horizon", "u at the last time must be NaN (held on [t_k, t_k+1))")
    start_off = solved & finite & ~np.isclose(data["x"][:, 0], data["x0"], rtol=0, atol=1e-12).all(axis=1)
    if start_off.any():
        report.error("trajectory start", f"x at t = 0 differs from x0 in scenarios {_ids(np.flatnonzero(start_off))}")
    return solved & finite


def _check_input_bounds(
    plant: PlantModel, data: dict[str, np.ndarray], checkable: np.ndarray, report: IntegrityReport
) -> None:
    lower, upper = np.asarray(plant.input_lower), np.asarray(plant.input_upper)
    slack = 1e-7 * (1.0 + np.maximum(np.abs(lower), np.abs(upper)))
    u_applied = data["u"][:, :-1]
    outside = checkable & ((u_applied < lower - slack) | (u_applied > upper + slack)).any(axis=(1, 2))
    if outside.any():
        report.error(
            "input bounds",
            f"stored inputs outside [{lower.tolist()}, {upper.tolist()}] in scenarios {_ids(np.flatnonzero(outside))}",
        )


def _resimulation_sample(checkable: np.ndarray, sample: int, seed: int) -> np.ndarray:
    """``sample`` of the checkable scenarios (all where fewer), drawn by ``seed``, in order."""
    candidates = np.flatnonzero(checkable)
    if not candidates.size:
        return candidates
    return np.sort(np.random.default_rng(seed).choice(candidates, size=min(sample, candidates.size), replace=False))


def _resimulated(plant: PlantModel, data: dict[str, np.ndarray], scenario: int, dt: float) -> Resimulation:
    x0, u, w = data["x0"][scenario], data["u"][scenario, :-1], data["w"][scenario]
    x_ref, cost_ref = resimulate(plant, x0, u, w, dt)
    stored_x, stored_cost = data["x"][scenario], float(data["cost"][scenario])
    return Resimulation(
        scenario=scenario,
        state_error=float(np.max(np.abs(x_ref - stored_x)) / (1.0 + np.max(np.abs(stored_x)))),
        cost_error=abs(cost_ref - stored_cost) / (1.0 + abs(stored_cost)),
    )


#: Decoded bytes of trajectories (x, u, y) the damage check reads in full; above it, a sample of chunks.
DAMAGE_CHECK_BYTES = 32 * 2**20
DAMAGE_SAMPLE_CHUNKS = 8


def cheap_damage(url: str) -> list[str]:
    """What ``mpc-factory check`` would report as damage that cheap checks find, one line
    each: chunks of the 1-D variables that do not decode (all read), chunks of x, u, y
    that do not decode (all of them in a small store, a sample in a large one), and solved
    scenarios whose cost is not finite.  ``check`` reads and re-simulates everything."""
    store = TrajectoryStore(url)
    group = store.group()
    found: list[str] = []

    def decodes(name: str, chunk: int) -> np.ndarray | None:
        start, stop = store.chunk_bounds(chunk)
        try:
            return np.asarray(stored_array(group, name)[start:stop])
        except Exception as error:  # noqa: BLE001 - a truncated or garbled chunk file, a group in its place
            found.append(f"unreadable chunk: {name}, chunk {chunk} (scenarios {start}..{stop - 1}): {error}")
            return None

    columns: dict[str, np.ndarray] = {}
    for name in ("status", "cost", "x0", "w", "iterations", "solve_time"):
        parts = [decodes(name, chunk) for chunk in range(store.n_chunks)]
        decoded = [part for part in parts if part is not None]
        if len(decoded) == len(parts):
            columns[name] = np.concatenate(decoded)
    trajectories = [name for name in ("x", "u", "y") if name in group]
    size = sum(stored_array(group, name).nbytes for name in trajectories)
    chunks = list(range(store.n_chunks))
    if size > DAMAGE_CHECK_BYTES and len(chunks) > DAMAGE_SAMPLE_CHUNKS:
        chunks = sorted({int(i) for i in np.linspace(0, len(chunks) - 1, DAMAGE_SAMPLE_CHUNKS)})
    for name in trajectories:
        for chunk in chunks:
            decodes(name, chunk)
    if "status" in columns and "cost" in columns:
        solved = schema.solved_mask(columns["status"])
        bad = np.flatnonzero(solved & ~np.isfinite(columns["cost"]))
        if bad.size:
            found.append(f"non-finite solved data: cost of {bad.size} solved scenarios (first {int(bad[0])})")
    return found
