"""The store contract, in one place: the names, dims, codes and attributes of a
campaign store (docs/architecture.md, "The store contract"), which scenarios count as
solved, and the file names of the result datasets beside the stores."""

from __future__ import annotations

from importlib import metadata

import numpy as np

# 2: fatrop as the primary NLP solver (other local optima than schema 1's IPOPT), the
#    stage-ordered NLP, multi-start records (start, start_cost_spread).
# 3: fatrop's inertia correction (kappa_wplus 2, delta_w0 1e-6): other local optima than
#    schema 2's for the same config.
SCHEMA_VERSION = 3

# Store layouts: how the numbers sit in files (schema_version says what the numbers mean,
# so a layout change leaves it alone and a store of either layout resumes).
# 1 (no ``store_layout`` attribute): one file per chunk and variable; creation writes the
#   plan (x0, w, w_redraws, start) and status = pending for every scenario.
# 2: one zarr shard per work unit (a chunk of the API) and variable, inner chunks of at
#   most READ_CHUNK_MAX scenarios for reading (a writer pays for every inner chunk: one
#   unit of 1000 scenarios and 14 variables wrote 1.1x as long as unsharded in one inner
#   chunk, 3.1x in four, 3.4x in twenty, interleaved, on a loaded machine; a reader of one
#   scenario decodes up to 1024, 6 MB of reactor trajectories x); creation writes metadata only (x0, w and
#   w_redraws are written by the unit that solves them, absent scenarios read as fill
#   values); the work-unit index WORK_UNIT_INDEX is each unit's commit mark.
STORE_LAYOUT = 2
READ_CHUNK_MAX = 1024
WORK_UNIT_INDEX = "work_unit_counts"
#: The index's columns: scenarios of a finished work unit by outcome; all zero = not done.
INDEX_OUTCOMES = ("solved", "solved_on_fallback", "failed")
#: One object per work unit that failed before any solve (its OCP could not be built on
#: a worker): its scenarios count as failed until the unit is committed, and the unit,
#: having no index entry, is still work a resume does.
UNATTEMPTED_MARKS = "work_unit_unattempted"
#: The ``scenario`` coordinate is the one per-scenario array creation writes (an index
#: xarray needs): in chunks this long, a handful of files even at 10^7 scenarios.
COORDINATE_CHUNK = 1_000_000

PENDING, SOLVED, SOLVED_ON_FALLBACK, FAILED = 0, 1, 2, 3
STATUS_MEANINGS = ("pending", "solved", "solved_on_fallback", "failed")
SOLVED_CODES = (SOLVED, SOLVED_ON_FALLBACK)
STATUS_BY_OUTCOME = {"solved": SOLVED, "solved_on_fallback": SOLVED_ON_FALLBACK, "failed": FAILED}
SOLVED_MEANINGS = tuple(STATUS_MEANINGS[code] for code in SOLVED_CODES)

#: The sweep flow's results Dataset, ``<results>/sweep.zarr`` (storage.results).
RESULTS_STORE = "sweep.zarr"
#: The baselines flow's closed-loop Dataset, ``<out>/baselines.zarr`` (storage.baselines).
BASELINES_STORE = "baselines.zarr"
#: What a certify run writes (flows/certify.py), beside its certificate.md.
CERTIFICATE = "certificate.json"
#: The deployable controller's summary beside a reproduce run's report: its gaps, step
#: times and C library (the exported directory itself is sealed: nothing is added to it).
DEPLOYABLE_SUMMARY = "deployable.json"

#: Quantiles of the solve time that summaries and the dashboard report.
SOLVE_TIME_QUANTILES = (0.0, 0.1, 0.5, 0.9, 0.99, 1.0)


def solved_mask(status) -> np.ndarray:
    """Which scenarios hold an optimum (solved, or solved on the fallback solver)."""
    return np.isin(np.asarray(status), SOLVED_CODES)


def usable_in_both(ideal_status, nominal_status) -> np.ndarray:
    """Scenarios of a validation cloud solved in both its ideal (true w) and its nominal
    (w0) campaign: the only ones a comparison of the two may use."""
    return solved_mask(ideal_status) & solved_mask(nominal_status)


def solved_count(counts: dict[str, int]) -> int:
    """Solved scenarios of a counts mapping (``TrajectoryStore.counts()``)."""
    return sum(counts.get(name, 0) for name in SOLVED_MEANINGS)


def solve_time_summary(status, solve_time, quantiles=SOLVE_TIME_QUANTILES) -> dict[str, float]:
    """``q10``, ``q50``, ... (``q100`` the max), ``mean``, ``sum`` and ``n`` of the wall
    seconds of every attempted scenario with a finite time; empty if there is none."""
    times = np.asarray(solve_time, dtype=float)[np.asarray(status) != PENDING]
    times = times[np.isfinite(times)]
    if times.size == 0:
        return {}
    summary = {
        f"q{round(q * 100):02d}": float(v) for q, v in zip(quantiles, np.quantile(times, quantiles), strict=True)
    }
    summary.update(mean=float(times.mean()), sum=float(times.sum()), n=int(times.size))
    return summary


# IPOPT's return statuses that a campaign records, as CF flags; anything else is "other".
IPOPT_STATUSES = (
    "not_run",
    "Solve_Succeeded",
    "Solved_To_Acceptable_Level",
    "Infeasible_Problem_Detected",
    "Search_Direction_Becomes_Too_Small",
    "Diverging_Iterates",
    "User_Requested_Stop",
    "Feasible_Point_Found",
    "Maximum_Iterations_Exceeded",
    "Restoration_Failed",
    "Error_In_Step_Computation",
    "Maximum_CpuTime_Exceeded",
    "Not_Enough_Degrees_Of_Freedom",
    "Invalid_Problem_Definition",
    "Invalid_Option",
    "Invalid_Number_Detected",
    "Unrecoverable_Exception",
    "NonIpopt_Exception_Thrown",
    "Insufficient_Memory",
    "Internal_Error",
    "other",
    # fatrop reports success or not; appended so that schema 1's codes keep their meaning.
    "Fatrop_Succeeded",
    "Fatrop_Failed",
)


def ipopt_status_code(return_status: str) -> int:
    try:
        return IPOPT_STATUSES.index(return_status)
    except ValueError:
        return IPOPT_STATUSES.index("other")


# Variables written by a solve task, per chunk of scenarios; ``status`` goes last.
RESULT_VARIABLES = (
    "x",
    "u",
    "y",
    "cost",
    "iterations",
    "solve_time",
    "attempts",
    "ipopt_status",
    "start",
    "start_cost_spread",
)


def read_chunk_scenarios(unit_size: int) -> int:
    """Scenarios per inner (read) chunk of a shard of ``unit_size``: the largest divisor of
    the unit within READ_CHUNK_MAX (zarr needs the shard to be a whole number of chunks)."""
    return max(d for d in range(1, min(unit_size, READ_CHUNK_MAX) + 1) if unit_size % d == 0)


PACKAGES_RECORDED = ("mpc-data-factory", "casadi", "numpy", "xarray", "zarr")


def writer_versions() -> dict[str, str]:
    versions = {}
    for name in PACKAGES_RECORDED:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def status_attrs() -> dict:
    return {
        "long_name": "solve outcome",
        "flag_values": np.arange(len(STATUS_MEANINGS), dtype=np.int8).tolist(),
        "flag_meanings": " ".join(STATUS_MEANINGS),
    }


def ipopt_status_attrs() -> dict:
    return {
        "long_name": "NLP solver (IPOPT or fatrop) return status of the attempt kept",
        "flag_values": list(range(len(IPOPT_STATUSES))),
        "flag_meanings": " ".join(IPOPT_STATUSES),
    }
