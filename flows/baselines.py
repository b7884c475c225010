"""The baselines flow: every controller of closed_loop.controllers on the validation cloud.

One task fits the window feedbacks (learned, learned + clock k, the paper's nominal
learner; exported under ``<out>/controllers/``), then one task per chunk of validation
scenarios runs all controllers on them in one closed loop (tasks.baselines); the NMPCs
solve their NLPs on line.  Each chunk's Dataset lands under ``<out>/chunks/``, recorded
chunks are reused, and ``<out>/baselines.zarr`` is rebuilt from all of them.  A chunk's
costs are a function of its scenarios only, so the Dataset's costs do not depend on the
chunk size or the workers; the time per step of a batched controller does.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Literal

from prefect import flow, get_run_logger
from pydantic import ConfigDict, Field, model_validator

from closed_loop.estimation import KalmanSettings
from flows.config import ClusterOptions
from flows.generate import counted_as_finished, task_runner_for, workers_report_here
from flows.runs import label_this_run
from flows.sweep import LearnerName
from learning.learners import DEPLOYABLE_KALMAN, deployable_anchor_sigma
from plants.model import get_model
from storage.baselines import chunk_key, chunk_recorded, open_chunk, write_baselines
from storage.store import TrajectoryStore
from storage.training import check_window_lengths
from tasks.baselines import usable_scenarios
from tasks.prefect_tasks import baseline_chunk_task, fit_feedbacks_task


class BaselinesConfig(ClusterOptions):
    """Which stores to compare on, the learned feedback's cell and the NMPCs' settings."""

    model_config = ConfigDict(extra="forbid")

    train_store: str = Field(..., min_length=1, description="Training campaign store (sampled w).")
    ideal_store: str = Field(..., min_length=1, description="Validation campaign solved with the true w (J*).")
    nominal_store: str = Field(..., min_length=1, description="The validation x0s solved with w = w0.")
    out: str = Field(
        "runs/baselines",
        min_length=1,
        description="Directory of the fitted feedbacks, the chunk records and baselines.zarr.",
    )
    M: int | None = Field(None, ge=0, description="Observation window of the learned feedbacks; empty: the plant's.")
    m: int | None = Field(
        None,
        ge=1,
        description="Receding moves per NLP of the learned feedbacks' training set; empty: the plant's largest.",
    )
    learner: LearnerName | None = Field(
        None,
        description="Learner of the window feedbacks; empty: the plant's (a classifier where it declares classes).",
    )
    seed: int = Field(0, ge=0, description="Learner seed.")
    every: int = Field(10, ge=1, description="K: steps between the NMPCs' re-solves (and estimates).")
    sigma_y: float = Field(1e-3, gt=0, description="Output noise (std) the CE NMPC's estimator assumes.")
    mode: Literal["per_horizon", "weighted"] = Field(
        "per_horizon", description="NMPC NLPs: one per remaining horizon, or one stage-weighted NLP of length N."
    )
    deployable: bool = Field(
        True,
        description="Also the deployable output feedback (a forest policy of (x, w, k) on an extended Kalman "
        "filter's estimate) and the same policy on the true x and w (the oracle).",
    )
    kalman_sigma_y: float = Field(
        0.05, gt=0, description="Output noise (std) the deployable controller's Kalman filter assumes."
    )
    deployable_classes: bool = Field(
        False,
        description="Snap the deployable controller's inputs to the plant's input classes, per input "
        "(its bang-bang values); off: it regresses u.",
    )
    anchor_steps: list[int] = Field(
        list(DEPLOYABLE_KALMAN.anchor_steps),
        description="Steps at which the deployable controller's filter restarts from the maximum a posteriori "
        "estimate of every output so far; empty: never.",
    )
    anchor_sigma_y: float | None = Field(
        None,
        gt=0,
        description="Output noise (std) the deployable controller's MAP restarts assume; empty: the design's "
        f"{DEPLOYABLE_KALMAN.anchor_sigma_y:g} on exact outputs, output_noise otherwise.",
    )
    output_noise: float = Field(
        0.0, ge=0, description="Measurement noise (std, output units) every controller sees; 0: exact outputs."
    )
    noise_seed: int = Field(
        0, ge=0, description="Seed of the measurement noise and dropouts (scenario i: stream (seed, i))."
    )
    dropout_rate: float = Field(
        0.0,
        ge=0,
        le=0.5,
        description="Also run every controller that reads outputs with each reading lost at this rate "
        "(held: the last input applied again, the last good reading seen); 0: not run.",
    )
    chunk_size: int = Field(10, ge=1, le=100_000, description="Validation scenarios per task.")
    n_scenarios: int | None = Field(
        None, ge=1, description="Only the first n usable validation scenarios (store order); empty: all."
    )

    @model_validator(mode="after")
    def _filter_settings_are_valid(self) -> BaselinesConfig:
        KalmanSettings(**deployable_filter(self))  # anchor_steps: refused here, before any work
        return self


def deployable_filter(config: BaselinesConfig) -> dict:
    """The deployable controller's filter settings (its MAP restarts' trust in the outputs:
    :func:`~learning.learners.deployable_anchor_sigma` unless the config names one)."""
    anchor_sigma_y = config.anchor_sigma_y or deployable_anchor_sigma(config.output_noise)
    return {
        "sigma_y": config.kalman_sigma_y,
        "anchor_steps": tuple(config.anchor_steps),
        "anchor_sigma_y": anchor_sigma_y,
    }


def _deployable_design(config: BaselinesConfig) -> dict:
    """The fields of the deployable controller's PolicyDesign (its filter's; classes when asked)."""
    return {"kalman": deployable_filter(config), **({"classes": True} if config.deployable_classes else {})}


def _store_context(url: str) -> dict:
    store = TrajectoryStore(url)
    return {"campaign_config": store.attrs["campaign_config"], "counts": store.counts()}


def _with_plant_defaults(config: BaselinesConfig) -> BaselinesConfig:
    """``config`` with M, m and the learner the plant declares where they are empty,
    checked against the campaigns' horizons."""
    plant = get_model(TrajectoryStore(config.train_store).spec.model)
    defaults = {"M": plant.study_sizes.M, "m": max(plant.study_sizes.m_values), "learner": plant.learner}
    config = config.model_copy(update={k: v for k, v in defaults.items() if getattr(config, k) is None})
    horizon = TrajectoryStore(config.ideal_store).spec.grid.horizon
    train_horizon = TrajectoryStore(config.train_store).spec.grid.horizon
    check_window_lengths(config.M, config.m, min(horizon, train_horizon))
    return config


def _validation_chunks(config: BaselinesConfig) -> list[list[int]]:
    """The usable validation scenarios (the first ``n_scenarios``), by ``chunk_size``."""
    scenarios = usable_scenarios(config.ideal_store, config.nominal_store)[: config.n_scenarios]
    if not scenarios:
        raise ValueError(
            f"ideal_store, nominal_store: no validation scenario is solved in both "
            f"({config.ideal_store}, {config.nominal_store})"
        )
    return [scenarios[i : i + config.chunk_size] for i in range(0, len(scenarios), config.chunk_size)]


def _closed_loop_settings(config: BaselinesConfig) -> dict[str, Any]:
    settings: dict[str, Any] = {"every": config.every, "sigma_y": config.sigma_y, "mode": config.mode}
    if config.output_noise > 0 or config.dropout_rate > 0:
        settings |= {"output_noise": config.output_noise, "noise_seed": config.noise_seed}
    if config.dropout_rate > 0:  # absent at 0, so that the records of a run without dropouts keep their keys
        settings["dropout_rate"] = config.dropout_rate
    return settings


def _fit_feedbacks(runner, config: BaselinesConfig) -> dict:
    """The fitted feedbacks' manifest (one task; reused when the fit is the same)."""
    return runner.submit(
        fit_feedbacks_task,
        parameters={
            "train_url": config.train_store,
            "nominal_url": config.nominal_store,
            "directory": str(Path(config.out) / "controllers"),
            "M": config.M,
            "m": config.m,
            "learner": config.learner,
            "seed": config.seed,
            "design": _deployable_design(config) if config.deployable else None,
        },
    ).result()


def _run_chunks(runner, config: BaselinesConfig, todo: list[tuple[str, list[int]]], manifest, context, settings):
    """One task per chunk left to record; their summaries as they finish."""
    futures = [
        runner.submit(
            baseline_chunk_task,
            parameters={
                "ideal_url": config.ideal_store,
                "nominal_url": config.nominal_store,
                "scenarios": chunk,
                "manifest": manifest,
                "settings": settings,
                "directory": str(Path(config.out)),
                "key": key,
                "context": context,
            },
        )
        for key, chunk in todo
    ]
    stage = "every controller on the validation cloud (baselines)"
    return [future.result() for future in counted_as_finished(futures, stage)]


@flow(
    name="baselines",
    description="Every controller on the validation cloud: replays, NMPCs, learned feedbacks.",
    validate_parameters=True,
)
def baselines(config: BaselinesConfig) -> dict[str, Any]:
    label_this_run()
    started = time.perf_counter()
    config = _with_plant_defaults(config)
    chunks = _validation_chunks(config)
    out = Path(config.out)
    settings = _closed_loop_settings(config)
    timings: dict[str, float] = {}
    with task_runner_for(config) as runner, workers_report_here():
        fit_started = time.perf_counter()
        manifest = _fit_feedbacks(runner, config)
        timings["fit"] = time.perf_counter() - fit_started
        context = {
            "fit": manifest["fit"],
            "settings": settings,
            "ideal": _store_context(config.ideal_store),
            "nominal": _store_context(config.nominal_store),
        }
        keys = [chunk_key(context, chunk) for chunk in chunks]
        # A chunk recorded in an older layout (a JSON record) is computed again (same costs).
        todo = [(key, chunk) for key, chunk in zip(keys, chunks, strict=True) if not chunk_recorded(out, key)]
        n_scenarios = sum(len(chunk) for chunk in chunks)
        get_run_logger().info(
            "%d scenarios in %d chunks, %d already recorded", n_scenarios, len(chunks), len(chunks) - len(todo)
        )
        closed_loop_started = time.perf_counter()
        summaries = _run_chunks(runner, config, todo, manifest, context, settings)
        timings["closed loops"] = time.perf_counter() - closed_loop_started
    url = write_baselines(out, [open_chunk(out, key) for key in keys])
    timings["total"] = time.perf_counter() - started
    return {
        "results": url,
        "scenarios": n_scenarios,
        "chunks": len(chunks),
        "computed": len(todo),
        "reused": len(chunks) - len(todo),
        "timings": timings,
        "summaries": summaries,
        "controllers": str(out / "controllers"),
    }
