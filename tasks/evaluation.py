"""One cell of the trade-off grid: derive, fit, simulate in closed loop, score.

No NLP is solved here: the training set comes from the training store, J* from the
ideal validation store, and the nominal controller from the nominal validation store
(the validation x0s solved with w = w0, as in the paper).

Scores (``scores``): ``held_out`` (default) scores the learned controller itself, by
scenario on the ideal validation campaign's own (M, m) samples (scenarios drawn like
the training ones and never trained on) and by sample out of bag; it fits two forests
per cell (learned, nominal).  ``splits`` is the paper's 33 % splits, two more fits.
The closed-loop costs and every metric made from them are the same either way.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Literal

import numpy as np
import xarray as xr

from closed_loop.features import FeatureMap
from closed_loop.feedback import Warmup
from closed_loop.metrics import ClosedLoopMetrics, closed_loop_metrics
from closed_loop.simulation import simulate_closed_loops
from closed_loop.windows import append_clock
from learning.learners import FittedController, PolicyDesign, fit_controller, fit_policy, learner_spec
from plants.labels import Bins
from plants.model import get_model
from storage import schema
from storage.training import derive_training_set


@dataclass
class CellResult:
    metrics: ClosedLoopMetrics
    learned: FittedController
    nominal: FittedController
    scenario: np.ndarray
    j_ideal: np.ndarray
    j_nominal: np.ndarray
    j_learned: np.ndarray
    n_samples: int


def solved_ids(ds: xr.Dataset, limit: int | None = None) -> np.ndarray:
    """Ids of the solved scenarios of a store, the first ``limit`` (n_q) of them when given."""
    ids = ds["scenario"].values[schema.solved_mask(ds["status"].values)]
    if limit is not None:
        if limit > ids.size:
            raise ValueError(f"n_q: must be <= {ids.size} (solved scenarios in the store), got {limit}")
        ids = ids[:limit]
    return ids


def fit_on_store(
    ds: xr.Dataset,
    M: int,
    m: int,
    learner: str,
    seed: int,
    *,
    n_q: int | None = None,
    bins: Bins | None = None,
    evaluate_splits: bool = True,
    validation_ds: xr.Dataset | None = None,
    clock: bool = False,
) -> tuple[FittedController, int]:
    """Fit ``learner`` on the (M, m) training set of the first ``n_q`` solved scenarios.

    Classes are the model's ``input_bins`` unless ``bins`` is given.  With
    ``validation_ds`` (a campaign of other scenarios) the controller is scored on that
    campaign's (M, m) samples and out of bag instead of on 33 % splits (no extra fit).
    With ``clock`` the time index k of each sample is one more feature
    (:func:`closed_loop.windows.append_clock`, what ``WindowFeedback(clock=True)`` feeds).
    """
    plant = get_model(ds.attrs["model"])
    bins = bins or plant.input_bins
    spec = learner_spec(learner)
    if spec.target_kind == "classes" and bins is None:
        raise ValueError(f"learner: model {plant.name!r} declares no input_bins; use a regressor")
    scenarios = None if n_q is None else solved_ids(ds, n_q)
    train = derive_training_set(
        ds, M, m, targets=spec.target_kind, bins=bins, scenarios=scenarios, past_inputs=spec.past_inputs
    )
    validation = None
    if evaluate_splits and validation_ds is not None:
        held_out = derive_training_set(
            validation_ds, M, m, targets=spec.target_kind, bins=bins, past_inputs=spec.past_inputs
        )
        validation = (append_clock(held_out.features, held_out.k) if clock else held_out.features, held_out.targets)
    features = append_clock(train.features, train.k) if clock else train.features
    controller = fit_controller(
        features,
        train.targets,
        train.scenario,
        M=M,
        input_lower=plant.input_lower,
        input_upper=plant.input_upper,
        learner=learner,
        bins=bins,
        seed=seed,
        evaluate_splits=evaluate_splits,
        validation=validation,
    )
    controller.model_name = ds.attrs["model"]  # an exported controller names its plant
    return controller, len(train)


def evaluate_cell(
    train_ds: xr.Dataset,
    ideal_ds: xr.Dataset,
    nominal_ds: xr.Dataset,
    *,
    M: int,
    m: int,
    learner: str = "rf_classifier",
    seed: int = 0,
    n_q: int | None = None,
    warmup: Warmup = Warmup(),
    scores: Literal["held_out", "splits"] = "held_out",
) -> CellResult:
    if scores not in ("held_out", "splits"):
        raise ValueError(f"scores: must be 'held_out' or 'splits', got {scores!r}")
    plant = get_model(ideal_ds.attrs["model"])
    learned, n_samples = fit_on_store(
        train_ds, M, m, learner, seed, n_q=n_q, validation_ds=ideal_ds if scores == "held_out" else None
    )
    nominal, _ = fit_on_store(nominal_ds, M, m, learner, seed, evaluate_splits=False)
    solved = schema.solved_mask(ideal_ds["status"].values)
    ideal = ideal_ds.isel(scenario=np.flatnonzero(solved))
    x0, w = ideal["x0"].values, ideal["w"].values
    horizon = ideal.sizes["time"] - 1
    dt = float(ideal["time"].values[1] - ideal["time"].values[0])
    substeps = int(json.loads(ideal.attrs["campaign_config"])["substeps"])

    # Both controllers share the learner, hence the features; one batch for both.
    nominal_run, learned_run = simulate_closed_loops(
        plant,
        [nominal, learned],
        x0,
        w,
        M=M,
        horizon=horizon,
        dt=dt,
        substeps=substeps,
        warmup=warmup,
        past_inputs=learned.past_inputs,
    )
    j_ideal = ideal["cost"].values
    j_nominal, j_learned = nominal_run.cost, learned_run.cost
    return CellResult(
        metrics=closed_loop_metrics(j_ideal, j_nominal, j_learned, seed=seed),
        learned=learned,
        nominal=nominal,
        scenario=ideal["scenario"].values,
        j_ideal=j_ideal,
        j_nominal=j_nominal,
        j_learned=j_learned,
        n_samples=n_samples,
    )


def nominal_replay_costs(ideal_ds: xr.Dataset, nominal_ds: xr.Dataset, scenarios=None) -> np.ndarray:
    """Closed-loop cost of the *nominal open-loop replay* on each validation scenario:
    the optimum of its x0 under w0 (the nominal store's inputs) applied blindly to the
    plant with the true w (the ideal store's).  It knows x0; no NLP is solved.  NaN
    where either campaign did not solve the scenario."""
    from closed_loop.controllers import Knowledge, OpenLoopReplay, simulate_controllers

    ids = ideal_ds["scenario"].values if scenarios is None else np.asarray(scenarios)
    ideal, nominal = ideal_ds.sel(scenario=ids), nominal_ds.sel(scenario=ids)
    if not np.array_equal(ideal["x0"].values, nominal["x0"].values):
        raise ValueError("nominal store: its x0s are not the ideal validation campaign's")
    usable = schema.usable_in_both(ideal["status"].values, nominal["status"].values)
    costs = np.full(ids.size, np.nan)
    if not usable.any():
        return costs
    plant = get_model(ideal_ds.attrs["model"])
    horizon = ideal.sizes["time"] - 1
    config = json.loads(ideal_ds.attrs["campaign_config"])
    replay = OpenLoopReplay("nominal replay", nominal["u"].values[usable, :horizon], Knowledge(x0=True))
    run = simulate_controllers(
        plant,
        [replay],
        ideal["x0"].values[usable],
        ideal["w"].values[usable],
        horizon=horizon,
        dt=float(config["dt"]),
        substeps=int(config["substeps"]),
    )
    costs[usable] = run[replay.name].cost
    return costs


def fit_policy_on_store(
    ds: xr.Dataset, design: PolicyDesign, seed: int, *, n_q: int | None = None
) -> tuple[FittedController, int]:
    """The deployable controller (:class:`learning.learners.PolicyDesign`) fitted on the
    first ``n_q`` solved scenarios of ``ds``: samples (x_k, w, k) -> u*_k at every
    ``design.stride``-th step of each stored optimal trajectory."""
    (controller,), samples = fit_policies_on_store(ds, [design], seed, n_q=n_q)
    return controller, samples


def fit_policies_on_store(
    ds: xr.Dataset, designs: list[PolicyDesign], seed: int, *, n_q: int | None = None
) -> tuple[list[FittedController], int]:
    """:func:`fit_policy_on_store` for each of ``designs`` (forests of one stride) on samples
    derived once from ``ds``."""
    if len({design.stride for design in designs}) != 1:
        raise ValueError(f"designs: must share one stride, got {[design.stride for design in designs]}")
    plant = get_model(ds.attrs["model"])
    horizon = ds.sizes["time"] - 1
    scenarios = None if n_q is None else solved_ids(ds, n_q)
    train = derive_training_set(
        ds, 0, horizon, targets="inputs", scenarios=scenarios, feature_map=FeatureMap("state+w+clock")
    )
    taken = train.k % designs[0].stride == 0
    controllers = [
        fit_policy(
            train.features[taken],
            train.targets[taken],
            design=design,
            model_name=ds.attrs["model"],
            input_lower=plant.input_lower,
            input_upper=plant.input_upper,
            seed=seed,
            bins=plant.input_bins,
        )
        for design in designs
    ]
    return controllers, int(taken.sum())
