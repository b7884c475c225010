"""The baselines stage as plain Python: fit the window feedbacks once, then run every
controller (closed_loop.baselines) on one chunk of validation scenarios and record it.

Called by the baselines flow's Prefect tasks inside Dask workers.  The fitted
feedbacks travel as exported controllers on disk (learning.export, skops + JSON), not
as pickles in every task; a worker loads each once, and builds the NMPCs' NLPs once.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from closed_loop.baselines import BaselineRun, LearnedFeedback, NmpcSettings, nmpc_machinery, run_baselines
from closed_loop.features import FeatureMap
from closed_loop.feedback import output_noise
from closed_loop.simulation import MeasurementFaults, measurement_faults
from learning.controller_schema import FORMAT_VERSION as CONTROLLER_FORMAT
from learning.export import export_controller, load_controller
from learning.learners import PolicyDesign
from plants.model import get_model
from storage import schema
from storage.baselines import chunk_dataset, save_chunk_dataset
from storage.results import load_record, save_record
from storage.store import TrajectoryStore
from tasks.evaluation import fit_on_store, fit_policy_on_store
from tasks.sweeping import loaded_store

MANIFEST = "manifest"


def feedback_names(M: int, m: int) -> dict[str, str]:
    """The learned feedbacks of the comparison, by role."""
    return {
        "learned": f"learned (M={M}, m={m})",
        "clocked": f"learned + clock k (M={M}, m={m})",
        "paper_nominal": f"paper's nominal learner (M={M}, m={m})",
        "deployable": "learned policy on a Kalman estimate",
        "oracle": "learned policy on the true x, w (oracle)",
    }


def usable_scenarios(ideal_url: str, nominal_url: str) -> list[int]:
    """Validation scenario ids solved in both the ideal and the nominal campaign."""
    ideal, nominal = TrajectoryStore(ideal_url), TrajectoryStore(nominal_url)
    ids = ideal.dataset()["scenario"].values
    both = schema.usable_in_both(ideal.status(), nominal.status())
    return [int(s) for s in ids[both]]


def fit_feedbacks(
    train_url: str,
    nominal_url: str,
    directory: str,
    *,
    M: int,
    m: int,
    learner: str,
    seed: int,
    design: dict | None = None,
) -> dict:
    """Fit the learned feedback (training store), its clocked variant and the paper's
    nominal learner (nominal store, same (M, m)), and with ``design``
    (:class:`learning.learners.PolicyDesign`'s fields) the deployable policy on a
    Kalman estimate and the same policy on the true (x, w) (the oracle); export them
    under ``directory`` and return the manifest (``directory/manifest.json``).  A
    manifest of the same fit is reused: nothing is fitted again."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    train, nominal = loaded_store(train_url), loaded_store(nominal_url)
    fit = {
        "M": M,
        "m": m,
        "learner": learner,
        "seed": seed,
        "train": train.attrs["campaign_config"],
        "train_counts": TrajectoryStore(train_url).counts(),
        "nominal": nominal.attrs["campaign_config"],
        "nominal_counts": TrajectoryStore(nominal_url).counts(),
        "design": None if design is None else _policy_design(design).describe(),
        # A fit exported in an older format would no longer load: it is refitted.
        "export_format": CONTROLLER_FORMAT,
    }
    previous = load_record(out, MANIFEST)
    if previous is not None and previous["fit"] == fit:
        return previous
    names = feedback_names(M, m)
    feedbacks = [
        _fit_window_feedback(role, store_url, clock, out, names, M=M, m=m, learner=learner, seed=seed)
        for role, store_url, clock in (
            ("learned", train_url, False),
            ("clocked", train_url, True),
            ("paper_nominal", nominal_url, False),
        )
    ]
    if design is not None:
        feedbacks += _fit_policies(train_url, out, names, _policy_design(design), seed)
    manifest = {"fit": fit, "feedbacks": feedbacks}
    save_record(out, MANIFEST, manifest)
    return manifest


def _fit_window_feedback(
    role: str, store_url: str, clock: bool, directory: Path, names: dict, *, M: int, m: int, learner: str, seed: int
) -> dict:
    """One of the paper's window feedbacks fitted on ``store_url`` and exported under
    ``directory / role``: its manifest entry."""
    started = time.perf_counter()
    store = loaded_store(store_url)
    controller, n_samples = fit_on_store(store, M, m, learner, seed, evaluate_splits=False, clock=clock)
    path = directory / role
    export_controller(
        controller,
        path,
        output_names=[str(v) for v in store["output"].values],
        dt=float(store["time"].values[1]),
        warmup="pad",
        training={"store": store_url, "M": M, "m": m, "clock": clock, "samples": n_samples},
    )
    return {
        "name": names[role],
        "role": role,
        "path": str(path),
        "clock": clock,
        "fit_seconds": time.perf_counter() - started,
    }


def _policy_design(fields: dict) -> PolicyDesign:
    """``fields`` override :class:`~learning.learners.PolicyDesign`'s defaults, its filter's included."""
    fields = dict(fields)
    kalman = replace(PolicyDesign().kalman, **fields.pop("kalman", {}))
    return PolicyDesign(kalman=kalman, **fields)


def _fit_policies(train_url: str, directory: Path, names: dict, design: PolicyDesign, seed: int) -> list[dict]:
    """The deployable policy and its oracle: one forest, exported with either feature map."""
    started = time.perf_counter()
    train = loaded_store(train_url)
    design = design.fitted_to(train.sizes["time"] - 1)
    controller, n_samples = fit_policy_on_store(train, design, seed)
    seconds = time.perf_counter() - started
    entries = []
    for role, feature_map in (("deployable", design.feature_map), ("oracle", FeatureMap("state+w+clock"))):
        path = directory / role
        export_controller(
            replace(controller, feature_map=feature_map),
            path,
            output_names=[str(v) for v in train["output"].values],
            dt=float(train["time"].values[1]),
            warmup="none",
            training={"store": train_url, "design": design.describe(), "samples": n_samples},
        )
        entries.append({"name": names[role], "role": role, "path": str(path), "clock": True, "fit_seconds": seconds})
    return entries


def learned_feedback(entry: dict, controller) -> LearnedFeedback:
    """The closed loop's view of a manifest entry and its loaded controller."""
    return LearnedFeedback(
        entry["name"],
        controller,
        controller.M,
        past_inputs=controller.past_inputs,
        clock=entry["clock"],
        feature_map=controller.feature_map,
    )


@lru_cache(maxsize=8)
def cached_feedback(path: str, digest: str):
    return load_controller(path)


@lru_cache(maxsize=2)
def cached_machinery(model_name: str, horizon: int, settings: NmpcSettings, dt: float, substeps: int):
    return nmpc_machinery(get_model(model_name), horizon, settings, dt=dt, substeps=substeps)


def paired_scenarios(ideal_url: str, nominal_url: str, scenarios: list[int]):
    """The ``scenarios`` of the ideal and the nominal store (checked to share their x0s),
    their plant and (horizon, dt, substeps)."""
    ideal = loaded_store(ideal_url).sel(scenario=list(scenarios))
    nominal = loaded_store(nominal_url).sel(scenario=list(scenarios))
    if not np.array_equal(ideal["x0"].values, nominal["x0"].values):
        raise ValueError("nominal store: its x0s are not the ideal validation campaign's")
    config = json.loads(ideal.attrs["campaign_config"])
    grid = (ideal.sizes["time"] - 1, float(config["dt"]), int(config["substeps"]))
    return ideal, nominal, get_model(ideal.attrs["model"]), grid


def run_chunk(
    ideal_url: str,
    nominal_url: str,
    scenarios: list[int],
    manifest: dict,
    settings: dict,
    directory: str,
    key: str,
    context: dict,
) -> dict:
    """Every controller on the validation ``scenarios``; writes the chunk's Dataset under
    ``directory`` (storage.baselines) and returns a summary, no arrays."""
    started = time.perf_counter()
    ideal, nominal, plant, (horizon, dt, substeps) = paired_scenarios(ideal_url, nominal_url, scenarios)
    settings = dict(settings)
    noise_sigma, noise_seed = float(settings.pop("output_noise", 0.0)), int(settings.pop("noise_seed", 0))
    dropout_rate = float(settings.pop("dropout_rate", 0.0))
    noise = output_noise(noise_sigma, noise_seed, scenarios, horizon, plant.n_y) if noise_sigma > 0 else None
    nmpc = NmpcSettings(**settings)
    build_started = time.perf_counter()
    machinery = cached_machinery(plant.name, horizon, nmpc, dt, substeps)
    build_seconds = time.perf_counter() - build_started
    digest = json.dumps(manifest["fit"], sort_keys=True)
    feedbacks = [learned_feedback(entry, cached_feedback(entry["path"], digest)) for entry in manifest["feedbacks"]]
    # run_baselines' arguments: the closed loops of every controller on these scenarios.
    loops = (
        (
            plant,
            ideal["x0"].values,
            ideal["w"].values,
            ideal["u"].values[:, :horizon],
            nominal["u"].values[:, :horizon],
        ),
        {"feedbacks": feedbacks, "settings": nmpc, "horizon": horizon, "dt": dt, "substeps": substeps},
    )
    run = run_baselines(*loops[0], **loops[1], machinery=machinery, output_noise=noise)
    dropout = None
    if dropout_rate > 0:
        dropout = (dropout_rate, _under_dropout(loops, machinery, dropout_rate, noise_seed, scenarios, noise))
    save_chunk_dataset(directory, key, chunk_dataset(run, ideal, context, dropout))
    return {
        "key": key,
        "scenarios": len(scenarios),
        "seconds": time.perf_counter() - started,
        "build_seconds": build_seconds,
        "failed_solves": int(sum(v.sum() for v in run.failed_solves.values())),
        "failed_estimates": int(sum(v.sum() for v in run.failed_estimates.values())),
    }


def _under_dropout(loops: tuple, machinery, rate: float, seed: int, scenarios: list[int], noise) -> BaselineRun:
    """The controllers that read outputs again, each reading lost at ``rate`` (the faults
    of (seed, scenario id), on top of the noise) and held."""
    plant, horizon = loops[0][0], loops[1]["horizon"]
    faults = measurement_faults(MeasurementFaults(dropout_rate=rate), seed, scenarios, horizon, plant.n_y)
    return run_baselines(
        *loops[0],
        **loops[1],
        machinery=machinery,
        output_noise=faults if noise is None else faults + noise,
        output_feedback_only=True,
        hold_lost_readings=True,
    )
