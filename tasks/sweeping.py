"""One sweep cell as plain Python: derive, fit, evaluate in closed loop, make a record.

Called by the sweep flow's Prefect task inside a Dask worker; solves no NLP (the
record carries the number of solves the worker made meanwhile, which must be 0).
"""

from __future__ import annotations

import hashlib
from functools import lru_cache
from typing import Any, Literal

import xarray as xr

from closed_loop.feedback import Warmup
from closed_loop.metrics import ClosedLoopMetrics
from learning.export import export_controller
from learning.learners import SplitScore
from optimal_control.ocp import OcpSolver
from plants.model import get_model
from storage.store import TrajectoryStore
from tasks.evaluation import CellResult, evaluate_cell


def loaded_store(url: str) -> xr.Dataset:
    """A worker loads each (small) store once and keeps it for the cells it runs.

    The cache is keyed by the store's status too: a long-lived worker of an external
    cluster must not keep serving a store that has been resumed since.
    """
    status = TrajectoryStore(url).status()
    return _loaded_at(url, hashlib.sha256(status.tobytes()).hexdigest())


@lru_cache(maxsize=8)
def _loaded_at(url: str, status_digest: str) -> xr.Dataset:
    return TrajectoryStore(url).load()


#: How cells score their learner (tasks.evaluation); "splits": the paper's 33 % splits.
Scores = Literal["held_out", "splits"]
SCORES: Scores = "held_out"


def sweep_context(train_url: str, ideal_url: str, nominal_url: str, warmup: str, scores: str = SCORES) -> dict:
    """What a cell's result depends on besides the cell: the three campaigns, how many
    of their scenarios are solved (a resumed store gives new results), the warm-up, how
    the learner is scored."""
    context: dict[str, Any] = {"warmup": warmup, "scores": scores}
    for name, url in (("train", train_url), ("ideal", ideal_url), ("nominal", nominal_url)):
        store = TrajectoryStore(url)
        context[name] = store.attrs["campaign_config"]
        context[f"{name}_counts"] = store.counts()
    return context


def warmup_policy(name: str, model_name: str) -> Warmup:
    """``pad``, or hold the ``upper`` / ``lower`` input bound until M + 1 measurements exist."""
    plant = get_model(model_name)
    if name == "pad":
        return Warmup("pad")
    if name in ("upper", "lower"):
        return Warmup("constant", value=plant.input_upper if name == "upper" else plant.input_lower)
    raise ValueError(f"warmup: must be one of pad, upper, lower; got {name!r}")


def run_cell(
    train_url: str,
    ideal_url: str,
    nominal_url: str,
    cell: dict,
    *,
    warmup: str = "pad",
    context: dict | None = None,
    scores: Scores | None = None,
    export_to: str | None = None,
) -> dict:
    """One cell's record; ``scores`` defaults to the context's (else ``SCORES``).

    With ``export_to``, the cell's learned controller (the one its closed loop ran) is
    exported there (learning.export), so nobody has to fit it again to ship it.
    """
    solves_before = OcpSolver.solves_in_process
    ideal = loaded_store(ideal_url)
    result = evaluate_cell(
        loaded_store(train_url),
        ideal,
        loaded_store(nominal_url),
        M=int(cell["M"]),
        m=int(cell["m"]),
        learner=cell["learner"],
        seed=int(cell["seed"]),
        n_q=int(cell["n_q"]),
        warmup=warmup_policy(warmup, ideal.attrs["model"]),
        scores=scores or (context or {}).get("scores", SCORES),
    )
    if export_to:
        _export_learned(result, train_url, cell, warmup, export_to)
    scores_by_split = {s.split: s for s in result.learned.scores}
    return {
        "cell": dict(cell),
        "context": context or {},
        "metrics": {
            **_metrics_record(result.metrics),
            "n_samples": int(result.n_samples),
            "solves_during_cell": OcpSolver.solves_in_process - solves_before,
            **_accuracies(scores_by_split),
        },
        "confusion": {
            split: {"train": s.train_confusion.tolist(), "test": s.test_confusion.tolist()}
            for split, s in scores_by_split.items()
            if s.train_confusion is not None and s.test_confusion is not None
        },
        "score_estimates": {split: s.estimate for split, s in scores_by_split.items()},
        "scenario": result.scenario.tolist(),
        "J_ideal": result.j_ideal.tolist(),
        "J_nominal": result.j_nominal.tolist(),
        "J_learned": result.j_learned.tolist(),
    }


def _export_learned(result: CellResult, train_url: str, cell: dict, warmup: str, export_to: str) -> None:
    train = loaded_store(train_url)
    export_controller(
        result.learned,
        export_to,
        output_names=[str(v) for v in train["output"].values],
        dt=float(train["time"].values[1]),
        warmup=warmup,
        training={
            "store": train_url,
            "campaign_config": train.attrs["campaign_config"],
            "M": int(cell["M"]),
            "m": int(cell["m"]),
        },
    )


def _metrics_record(metrics: ClosedLoopMetrics) -> dict:
    return {
        "recovered_advantage": metrics.recovered_advantage,
        "recovered_advantage_low": metrics.recovered_advantage_ci[0],
        "recovered_advantage_high": metrics.recovered_advantage_ci[1],
        "recovered_ratio_of_means": metrics.recovered_ratio_of_means,
        "recovered_ratio_of_means_low": metrics.recovered_ratio_of_means_ci[0],
        "recovered_ratio_of_means_high": metrics.recovered_ratio_of_means_ci[1],
        "recovered_median_per_scenario": metrics.recovered_median_per_scenario,
        "gain_ideal": metrics.gain_ideal,
        "gain_learned": metrics.gain_learned,
        "learned_beats_ideal": metrics.learned_beats_ideal,
        "nominal_beats_ideal": metrics.nominal_beats_ideal,
    }


def _accuracies(scores_by_split: dict[str, SplitScore]) -> dict[str, float]:
    """Train and test accuracy by scenario and by sample; NaN for a regressor's scores."""
    accuracy = {}
    for split, suffix in (("by_scenario", ""), ("by_sample", "_by_sample")):
        score = scores_by_split.get(split)
        if score is not None and score.metric == "accuracy":
            test, train = score.test_score, score.train_score
        else:
            test = train = float("nan")
        accuracy[f"test_accuracy{suffix}"], accuracy[f"train_accuracy{suffix}"] = test, train
    return accuracy
