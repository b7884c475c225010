"""The numbers behind every figure, from a campaign Dataset or the sweep results.

Pure functions over xarray Datasets opened lazily (``xr.open_zarr``): each reads
only what it returns (the status, a few scenarios' trajectories), so a 100 000-scenario
store costs what its 1-D variables cost, never its trajectories.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import xarray as xr

from storage import schema
from storage.training import check_window_lengths

#: At most this many solved scenarios feed the dashboard's input histogram (the first ones).
MAX_INPUT_SCENARIOS = 2_000
#: Trajectories drawn in the campaign's trajectory plot.
N_TRAJECTORIES = 5
SOLVE_TIME_QUANTILES = (0.1, 0.5, 0.9, 1.0)

# --------------------------------------------------------------------------- campaign


def with_small_loaded(ds: xr.Dataset) -> xr.Dataset:
    """``ds`` with every variable that has no ``time`` dimension read into memory, once
    (status, cost, solve_time, w, x0, ...: a few bytes a scenario); the trajectories
    ``x``, ``u``, ``y`` stay lazy and are read only where a figure selects scenarios."""
    small = [name for name, v in ds.data_vars.items() if "time" not in v.dims]
    return ds.assign(ds[small].load().data_vars)


def campaign_config(ds: xr.Dataset) -> dict:
    """The campaign config stored as JSON in the attribute ``campaign_config``."""
    return json.loads(ds.attrs["campaign_config"])


def flag_meanings(variable: xr.DataArray) -> dict[int, str]:
    """Code -> meaning, decoded from the CF ``flag_values`` / ``flag_meanings``."""
    attrs = variable.attrs
    values = np.atleast_1d(np.asarray(attrs["flag_values"])).tolist()
    meanings = str(attrs["flag_meanings"]).split()
    if len(values) != len(meanings):
        raise ValueError(f"{variable.name}: {len(values)} flag_values but {len(meanings)} flag_meanings")
    return {int(v): m for v, m in zip(values, meanings, strict=True)}


def status_meanings(ds: xr.Dataset) -> dict[int, str]:
    return flag_meanings(ds["status"])


def status_counts(ds: xr.Dataset) -> dict[str, int]:
    """Scenarios per status meaning, every meaning listed (zeros included), in code order.

    Codes outside the flags are counted as ``unknown`` (only listed when present)."""
    status = np.asarray(ds["status"].values)
    meanings = status_meanings(ds)
    counts = {meaning: int(np.sum(status == code)) for code, meaning in sorted(meanings.items())}
    unknown = int(np.sum(~np.isin(status, list(meanings))))
    if unknown:
        counts["unknown"] = unknown
    return counts


def solved_fraction(counts: dict[str, int]) -> float:
    """(solved + solved_on_fallback) / all scenarios; 0 for an empty campaign."""
    total = sum(counts.values())
    return schema.solved_count(counts) / total if total else 0.0


def chunk_progress(ds: xr.Dataset) -> tuple[int, int]:
    """(chunks with no pending scenario, all chunks): the unit of work of a campaign."""
    status = np.asarray(ds["status"].values)
    size = int(ds.attrs.get("chunk_size") or max(status.size, 1))
    n_chunks = -(-status.size // size)
    done = sum(not np.any(status[i * size : (i + 1) * size] == schema.PENDING) for i in range(n_chunks))
    return int(done), int(n_chunks)


def solved_mask(ds: xr.Dataset) -> np.ndarray:
    return schema.solved_mask(ds["status"].values)


def solved_scenarios(ds: xr.Dataset) -> np.ndarray:
    """Ids of the solved scenarios (solved or solved on fallback), in order."""
    return np.asarray(ds["scenario"].values)[solved_mask(ds)]


def attempted_mask(ds: xr.Dataset) -> np.ndarray:
    return np.asarray(ds["status"].values) != schema.PENDING


def solve_times(ds: xr.Dataset) -> np.ndarray:
    """Wall seconds of every attempted scenario (finite ``solve_time``), sorted."""
    times = np.asarray(ds["solve_time"].values, dtype=float)[attempted_mask(ds)]
    return np.sort(times[np.isfinite(times)])


def solve_time_ecdf(ds: xr.Dataset) -> tuple[np.ndarray, np.ndarray]:
    """Empirical CDF of the solve times: sorted times and the fraction <= each."""
    times = solve_times(ds)
    return times, np.arange(1, times.size + 1) / max(times.size, 1)


def solve_time_quantiles(ds: xr.Dataset, q: tuple[float, ...] = SOLVE_TIME_QUANTILES) -> dict[float, float]:
    """Quantiles of the solve times (NaN when nothing was attempted)."""
    summary = schema.solve_time_summary(ds["status"].values, ds["solve_time"].values, q)
    return {float(p): summary.get(f"q{round(p * 100):02d}", float("nan")) for p in q}


def iterations(ds: xr.Dataset) -> np.ndarray:
    """Solver iterations (all attempts) of every attempted scenario."""
    return np.asarray(ds["iterations"].values)[attempted_mask(ds)]


def failures(ds: xr.Dataset, limit: int = 20) -> list[dict]:
    """The first ``limit`` failed scenarios: id, the solver's last status, attempts, iterations."""
    failed = np.flatnonzero(np.asarray(ds["status"].values) == schema.FAILED)[:limit]
    if failed.size == 0:
        return []
    rows = ds[[name for name in ("ipopt_status", "attempts", "iterations") if name in ds]]
    rows = rows.isel(scenario=failed).load()
    meanings = flag_meanings(ds["ipopt_status"]) if "ipopt_status" in ds else {}
    result = []
    for i, sid in enumerate(np.asarray(ds["scenario"].values)[failed]):
        code = int(rows["ipopt_status"].values[i]) if "ipopt_status" in rows else None
        result.append(
            {
                "scenario": int(sid),
                "solver_status": str(code) if code is None else meanings.get(code, str(code)),
                "attempts": int(rows["attempts"].values[i]) if "attempts" in rows else None,
                "iterations": int(rows["iterations"].values[i]) if "iterations" in rows else None,
            }
        )
    return result


def input_samples(ds: xr.Dataset, max_scenarios: int | None = MAX_INPUT_SCENARIOS) -> dict[str, np.ndarray]:
    """Finite optimal inputs of the first ``max_scenarios`` solved scenarios (all when
    None), per input name (the NaN at the last time is dropped)."""
    ids = solved_scenarios(ds)[:max_scenarios]
    names = [str(n) for n in ds["input"].values]
    if ids.size == 0:
        return {name: np.empty(0) for name in names}
    u = np.asarray(ds["u"].sel(scenario=ids).transpose("scenario", "time", "input").values)
    result = {}
    for j, name in enumerate(names):
        values = u[:, :, j].ravel()
        result[name] = values[np.isfinite(values)]
    return result


def w_nominal(ds: xr.Dataset) -> np.ndarray:
    from plants.model import get_model

    return np.asarray(get_model(ds.attrs["model"]).w_nominal, dtype=float)


def parameter_ratios(ds: xr.Dataset) -> xr.DataArray:
    """``w / w_nominal`` per (scenario, param): the sampled dispersion, 1 at nominal."""
    nominal = xr.DataArray(w_nominal(ds), dims="param", coords={"param": ds["param"].values})
    ratios = ds["w"].load() / nominal
    ratios.name = "w_ratio"
    ratios.attrs = {"long_name": "sampled parameter / nominal parameter"}
    return ratios


def ratio_summary(ratios: xr.DataArray) -> dict[str, dict[str, float]]:
    """Per parameter: mean, std (population), min, p5, median, p95, max of the ratios."""
    summary = {}
    for name in ratios["param"].values:
        values = np.asarray(ratios.sel(param=name).values, dtype=float)
        values = values[np.isfinite(values)]
        if values.size == 0:
            continue
        p5, p50, p95 = np.quantile(values, (0.05, 0.5, 0.95))
        summary[str(name)] = {
            "mean": float(values.mean()),
            "std": float(values.std()),
            "min": float(values.min()),
            "p5": float(p5),
            "median": float(p50),
            "p95": float(p95),
            "max": float(values.max()),
        }
    return summary


def trajectory_scenarios(ds: xr.Dataset, n: int = N_TRAJECTORIES) -> np.ndarray:
    """The first ``n`` solved scenarios: those drawn in the trajectory plot."""
    return solved_scenarios(ds)[:n]


def scenario_table(ds: xr.Dataset) -> dict[str, np.ndarray]:
    """One row per scenario of what is cheap to read for all of them: id, status, J*,
    the parameter ratios and x0 (columns ``w:<name>``, ``x0:<name>``)."""
    ratios = parameter_ratios(ds).transpose("scenario", "param").values
    x0 = ds["x0"].transpose("scenario", "state").values
    table = {
        "scenario": np.asarray(ds["scenario"].values),
        "status": np.asarray(ds["status"].values),
        "cost": np.asarray(ds["cost"].values, dtype=float),
    }
    for j, name in enumerate(ds["param"].values):
        table[f"w:{name}"] = ratios[:, j]
    for j, name in enumerate(ds["state"].values):
        table[f"x0:{name}"] = x0[:, j]
    return table


def scenario_trajectory(ds: xr.Dataset, scenario: int) -> xr.Dataset:
    """x, u, y, x0, w, cost and status of one scenario, loaded (one chunk read)."""
    if scenario not in ds.indexes["scenario"]:
        ids = ds["scenario"].values
        raise ValueError(f"scenario: must be one of the store's ids {int(ids[0])}..{int(ids[-1])}, got {scenario}")
    names = [n for n in ("x", "u", "y", "x0", "w", "cost", "status") if n in ds]
    return ds[names].sel(scenario=scenario).load()


def harvested_samples(horizon: int, M: int, m: int) -> np.ndarray:
    """The time indices k = M ... M+m-1 whose windows ``y_k ... y_{k-M}`` become samples
    (the paper's receding window); rejects (M, m) that do not fit the horizon."""
    check_window_lengths(M, m, horizon)
    return np.arange(M, M + m)


# --------------------------------------------------------------------------- results

GRID_DIMS = ("M", "m", "n_q", "learner", "seed")
#: The controllers of the sweep's per-scenario costs, in drawing order; any other
#: ``J_<name>`` variable (controllers added later) follows, labelled by its name.
CONTROLLER_LABELS = {
    "J_ideal": "ideal J* (w known)",
    "J_nominal": "paper's nominal (same M, m)",
    "J_learned": "learned output feedback",
}
#: Scalars whose interval the sweep stores beside them (``<name>_low``, ``<name>_high``).
INTERVAL_VARIABLES = ("recovered_advantage", "recovered_ratio_of_means")


def grid(results: xr.Dataset) -> dict[str, list]:
    """The values of every grid dimension."""
    return {dim: [v.item() if hasattr(v, "item") else v for v in results[dim].values] for dim in GRID_DIMS}


def scalar_variables(results: xr.Dataset) -> list[str]:
    """Per-cell numbers (no per-scenario dim), intervals' bounds excluded."""
    names = [
        str(name)
        for name, v in results.data_vars.items()
        if v.dims == GRID_DIMS and not str(name).endswith(("_low", "_high"))
    ]
    return sorted(names)


def controllers(results: xr.Dataset) -> list[str]:
    """Per-scenario cost variables ``J_*``, the known ones first."""
    present = [
        str(n) for n, v in results.data_vars.items() if str(n).startswith("J_") and "validation_scenario" in v.dims
    ]
    known = [n for n in CONTROLLER_LABELS if n in present]
    return known + sorted(set(present) - set(known))


def controller_label(name: str) -> str:
    return CONTROLLER_LABELS.get(name, name[2:].replace("_", " ") if name.startswith("J_") else name)


def _interval(results: xr.Dataset, variable: str, selection: xr.Dataset) -> tuple[xr.DataArray, xr.DataArray]:
    """Mean over seeds of the stored interval, else the min and max over seeds."""
    if f"{variable}_low" in results and f"{variable}_high" in results:
        return selection[f"{variable}_low"].mean("seed"), selection[f"{variable}_high"].mean("seed")
    return selection[variable].min("seed"), selection[variable].max("seed")


def curves(results: xr.Dataset, variable: str, n_q, learner) -> dict:
    """``variable`` against m, one curve per M (mean over seeds) with its interval."""
    names = [variable] + [f"{variable}_{s}" for s in ("low", "high") if f"{variable}_{s}" in results]
    selection = results[names].sel(n_q=n_q, learner=learner).load()
    low, high = _interval(results, variable, selection)
    mean = selection[variable].mean("seed")
    return {
        "m": np.asarray(results["m"].values),
        "M": np.asarray(results["M"].values),
        "mean": mean.transpose("M", "m").values,
        "low": low.transpose("M", "m").values,
        "high": high.transpose("M", "m").values,
    }


def heat_map(results: xr.Dataset, variable: str, n_q, learner) -> dict:
    """The (M, m) grid of ``variable`` (mean over seeds) with its interval: the same
    numbers as :func:`curves`, one cell per (M, m)."""
    return curves(results, variable, n_q, learner)


def cell_selection(results: xr.Dataset, cell: dict) -> xr.Dataset:
    return results.sel({dim: cell[dim] for dim in GRID_DIMS})


def controller_costs(results: xr.Dataset, cell: dict) -> dict[str, np.ndarray]:
    """Per validation scenario, the closed-loop cost of every controller of one cell."""
    names = controllers(results)
    selection = cell_selection(results[names], cell).load()
    return {name: np.asarray(selection[name].values, dtype=float) for name in names}


def gaps_to_ideal(costs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """(J - J*) / |J*| per scenario for every controller but the ideal one."""
    ideal = costs["J_ideal"]
    return {name: (values - ideal) / np.abs(ideal) for name, values in costs.items() if name != "J_ideal"}


def step_times(results: xr.Dataset, cell: dict) -> dict[str, float]:
    """Wall seconds per control step of every controller the results time
    (``step_time_<controller>``); empty when the sweep records none."""
    names = [str(n) for n in results.data_vars if str(n).startswith("step_time_")]
    if not names:
        return {}
    selection = cell_selection(results[names], cell).load()
    return {n[len("step_time_") :]: float(np.nanmedian(selection[n].values)) for n in names}


def accuracies(results: xr.Dataset, M, n_q, learner) -> dict[str, dict[str, np.ndarray]]:
    """Train and test accuracy, by scenario and by sample, against m: mean, min and max
    over seeds (NaN for a regressor, whose scores are not accuracies)."""
    names = [
        n
        for n in ("train_accuracy", "test_accuracy", "train_accuracy_by_sample", "test_accuracy_by_sample")
        if n in results
    ]
    selection = results[names].sel(M=M, n_q=n_q, learner=learner).load()
    return {
        name: {
            "m": np.asarray(results["m"].values),
            "mean": selection[name].mean("seed").values,
            "low": selection[name].min("seed").values,
            "high": selection[name].max("seed").values,
        }
        for name in names
    }


def load_records(results_dir) -> list[dict]:
    """Every cell record under ``<results_dir>/cells`` (the confusion matrices live there)."""
    directory = Path(results_dir) / "cells"
    if not directory.is_dir():
        return []
    return [json.loads(path.read_text()) for path in sorted(directory.glob("*.json"))]


def record_of(records: list[dict], cell: dict) -> dict | None:
    """The record of ``cell`` (the first when several sweeps evaluated it)."""
    for record in records:
        if all(record["cell"].get(dim) == cell[dim] for dim in GRID_DIMS):
            return record
    return None


def confusion(record: dict, split: str, side: str) -> np.ndarray | None:
    """The confusion matrix (true class x predicted class) of a record, or None."""
    matrix = record.get("confusion", {}).get(split, {}).get(side)
    return None if matrix is None else np.asarray(matrix, dtype=float)


def accuracy_of(matrix: np.ndarray) -> float:
    return float(np.trace(matrix) / max(matrix.sum(), 1))


# --------------------------------------------------------------------------- plant labels


def plant_of(model_name: str | None):
    """The registered plant named by a store, or None (an untrusted ``module:attr``
    model, or none named): labels then fall back to the stored names."""
    from plants.model import ModelNotAvailable, get_model

    if not model_name:
        return None
    try:
        return get_model(str(model_name))
    except ModelNotAvailable:
        return None


def axis_label(plant, name: str) -> str:
    """The plant's display name and unit of ``name`` (a state, input, output, parameter,
    ``time`` or ``cost``), or ``name`` itself when the plant is unknown."""
    return plant.axis_label(name) if plant is not None else name


def display_name(plant, name: str) -> str:
    return plant.display(name) if plant is not None else name


def class_labels(plant, n_classes: int) -> list[str]:
    """The input classes 1..n as "u_min (0.049)", from the plant's input bins."""
    if plant is None or plant.input_bins is None or len(plant.input_bins.classes) != n_classes:
        return [str(c) for c in range(1, n_classes + 1)]
    return [plant.class_label(c) for c in range(1, n_classes + 1)]


def solver_name(ds: xr.Dataset) -> str:
    """The NLP solver a campaign was solved with (its config's ``nlp_solver``)."""
    return str(campaign_config(ds).get("nlp_solver", "the NLP solver"))


def is_nominal(ds: xr.Dataset) -> bool:
    """A nominal campaign: every scenario at w = w0 (no dispersion to show)."""
    return bool(campaign_config(ds).get("nominal_w", False))


# --------------------------------------------------------------------------- controllers

#: A controller's colour, the same in every plot of the dashboard and the report: by
#: role, read from the name (the baselines stage's names, the sweep's J_* variables and
#: the report's labels). A controller of no known role (one added later) gets a colour
#: from its name's hash, stable across processes.
ROLE_COLOURS = {
    "ideal": "#000000",
    "replay": "#7f7f7f",
    "state_nmpc": "#1f77b4",
    "output_nmpc": "#9467bd",
    "clocked": "#17becf",
    "learned": "#d62728",
    "paper_nominal": "#2ca02c",
    "deployable": "#ff7f0e",
    "oracle": "#e377c2",
}
OTHER_COLOURS = ("#8c564b", "#bcbd22", "#393b79", "#637939", "#8c6d31", "#843c39")


def controller_role(name: str) -> str | None:
    text = CONTROLLER_LABELS.get(name, name).lower()
    if text.startswith(("ideal", "j*")):
        return "ideal"
    if "replay" in text:
        return "replay"
    if text.startswith("nominal nmpc"):
        return "state_nmpc"
    if text.startswith("ce output nmpc"):
        return "output_nmpc"
    if text.startswith("learned + clock"):
        return "clocked"
    if text.startswith("paper's nominal"):
        return "paper_nominal"
    if text.startswith("learned policy on a kalman"):
        return "deployable"
    if text.startswith("learned policy on the true"):
        return "oracle"
    if text.startswith("learned"):
        return "learned"
    return None


def controller_colour(name: str) -> str:
    role = controller_role(name)
    if role is not None:
        return ROLE_COLOURS[role]
    import hashlib

    digest = int(hashlib.sha1(str(name).encode()).hexdigest(), 16)
    return OTHER_COLOURS[digest % len(OTHER_COLOURS)]


def baselines_context(baselines: xr.Dataset) -> dict:
    """What the baselines stage ran: the feedbacks' fit (M, m, learner, seed), the
    NMPCs' settings, the validation stores' configs."""
    return json.loads(baselines.attrs["context"])


def baselines_plant(baselines: xr.Dataset):
    context = baselines_context(baselines)
    config = json.loads(context["ideal"]["campaign_config"])
    return plant_of(config.get("model"))


def paper_nominal_names(names) -> list[str]:
    return [n for n in names if controller_role(n) == "paper_nominal"]


def controller_comparisons(baselines: xr.Dataset) -> tuple[dict, np.ndarray, dict, dict]:
    """The baselines stage's Dataset on the metrics of closed_loop.metrics:
    ``(comparisons, J*, knows, step_times)``, every controller against the nominal replay
    and the paper's nominal learner, on one set of paired bootstrap resamples."""
    from closed_loop.baselines import REPLAY
    from closed_loop.metrics import compare_controllers, step_time_summary

    names = [str(n) for n in baselines["controller"].values]
    small = baselines[["cost", "J_ideal", "knows", "step_seconds"]].load()
    j_star = np.asarray(small["J_ideal"].values, dtype=float)
    costs = {name: small["cost"].sel(controller=name).values for name in names}
    comparisons = compare_controllers(
        costs, j_star, baselines=[b for b in (REPLAY,) if b in names] + paper_nominal_names(names)
    )
    knows = {name: str(small["knows"].sel(controller=name).item()) for name in names}
    step_times = {name: step_time_summary(small["step_seconds"].sel(controller=name).values) for name in names}
    return comparisons, j_star, knows, step_times


def _coloured(rows: list[dict]) -> list[dict]:
    return [{**row, "colour": controller_colour(row["controller"])} for row in rows]


def comparison_rows(comparisons: dict, knows: dict, step_times: dict) -> list[dict]:
    """closed_loop.metrics.controller_rows of the baselines stage's comparisons (over the
    nominal replay and the paper's nominal learner, where present), each with its colour:
    the rows the report's table, the dashboard's table and both gap-against-time figures
    show."""
    from closed_loop.baselines import REPLAY
    from closed_loop.metrics import controller_rows

    paper = paper_nominal_names(comparisons)
    rows = controller_rows(
        comparisons,
        headline=REPLAY if REPLAY in comparisons else None,
        paper_nominal=paper[0] if paper else None,
        knows=knows,
        step_times=step_times,
    )
    return _coloured(rows)


def baselines_rows(baselines: xr.Dataset) -> list[dict]:
    """:func:`comparison_rows` of every controller the baselines Dataset holds."""
    comparisons, _j_star, knows, step_times = controller_comparisons(baselines)
    return comparison_rows(comparisons, knows, step_times)


def sweep_rows(results: xr.Dataset, cell: dict) -> tuple[list[dict], int]:
    """closed_loop.metrics.controller_rows of one sweep cell's controllers, coloured (no
    replay, no timing unless the sweep timed them), on the scenarios where every cost is
    finite; and how many scenarios were left out."""
    from closed_loop.metrics import compare_controllers, controller_rows

    costs = controller_costs(results, cell)
    j_star = costs.pop("J_ideal")
    finite = np.isfinite(j_star) & np.all([np.isfinite(v) for v in costs.values()], axis=0)
    labelled = {controller_label(name): values[finite] for name, values in costs.items()}
    paper = controller_label("J_nominal") if "J_nominal" in costs else None
    comparisons = compare_controllers(labelled, j_star[finite], baselines=[paper] if paper else [])
    steps = step_times(results, cell)
    timed = {controller_label(f"J_{k}"): {"median_s": v, "p99_s": float("nan")} for k, v in steps.items()}
    knows = {label: "outputs only" for label in labelled}
    rows = controller_rows(comparisons, paper_nominal=paper, knows=knows, step_times=timed)
    return _coloured(rows), int((~finite).sum())


def scenario_gaps(baselines: xr.Dataset) -> dict[str, np.ndarray]:
    """(J - J*) / |J*| per validation scenario of every controller of the baselines."""
    small = baselines[["cost", "J_ideal"]].load()
    j_star = np.asarray(small["J_ideal"].values, dtype=float)
    return {
        str(name): (np.asarray(small["cost"].sel(controller=name).values, dtype=float) - j_star) / np.abs(j_star)
        for name in small["controller"].values
    }


def has_closed_loops(baselines: xr.Dataset) -> bool:
    return all(name in baselines for name in ("x", "u", "y"))


def closed_loop(baselines: xr.Dataset, scenario: int) -> xr.Dataset:
    """x, u, y and the cost of every controller on one validation scenario (loaded)."""
    ids = baselines["validation_scenario"].values
    if int(scenario) not in set(int(i) for i in ids):
        raise ValueError(
            f"scenario: must be one of the {ids.size} validation scenarios "
            f"{int(ids[0])}..{int(ids[-1])}, got {scenario}"
        )
    if not has_closed_loops(baselines):
        raise ValueError(
            "baselines.zarr: holds no closed-loop trajectories (written before they were stored); "
            "rerun the baselines stage to record them"
        )
    return baselines[["x", "u", "y", "cost", "J_ideal"]].sel(validation_scenario=int(scenario)).load()


def switching_times(time: np.ndarray, u: np.ndarray, plant=None) -> np.ndarray:
    """Times at which an input sequence switches: its input class changes (the plant's
    input bins), else it moves by more than 1 % of the input range."""
    u = np.asarray(u, dtype=float)
    u = u[np.all(np.isfinite(u), axis=1)] if u.ndim == 2 else u[np.isfinite(u)]
    if u.ndim == 1:
        u = u[:, None]
    if len(u) < 2:
        return np.empty(0)
    if plant is not None and plant.input_bins is not None and u.shape[1] == 1:
        level = plant.input_bins.classify(u[:, 0])
        changed = np.diff(level) != 0
    else:
        span = np.ptp(u, axis=0)
        span = np.where(span > 0, span, 1.0)
        changed = np.any(np.abs(np.diff(u, axis=0)) > 0.01 * span, axis=1)
    return np.asarray(time, dtype=float)[1 : len(u)][changed]
