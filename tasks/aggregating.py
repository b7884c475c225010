"""One aggregation round's work, plain Python (the aggregate flow only orchestrates).

Data aggregation (DAgger) with a data factory: the learned output feedback runs in
closed loop on a fresh cloud of (x0, w) drawn like the training campaign; the OCP is
solved from the states it visited (relabels, optimal_control.relabel) into a relabel store;
the learner is refitted on the union of the campaign and every round's relabels
(storage.training.derive_training_sets) and evaluated on the validation cloud, which
is never trained on.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import xarray as xr

from closed_loop.feedback import Warmup
from closed_loop.simulation import simulate_closed_loop
from learning.learners import FittedController, fit_controller, learner_spec
from optimal_control.campaign import CampaignSpec, RelabelCampaignSpec, RelabelSpec
from optimal_control.relabel import applied_digest
from plants.model import get_model
from plants.sampling import draw_scenarios
from storage import schema
from storage.training import derive_training_set, derive_training_sets
from tasks.evaluation import solved_ids


def cloud_seed(base_seed: int, round_index: int) -> int:
    """The relabel cloud of a round: its own stream, a 62-bit hash of (base seed, round),
    so never a campaign seed a person or ``reproduce`` picks (the flow checks it is
    neither the training nor the validation campaign's)."""
    state = np.random.SeedSequence([int(base_seed), int(round_index), 0x5E1ABE1]).generate_state(1, np.uint64)
    return int(state[0] >> np.uint64(2))


def fit_on_union(
    train_ds: xr.Dataset,
    relabel_datasets: list[xr.Dataset],
    *,
    M: int,
    m: int,
    learner: str,
    seed: int,
    n_q: int | None = None,
    relabel_m: int | None = None,
    validation_ds: xr.Dataset | None = None,
) -> tuple[FittedController, int]:
    """The learner fitted on the campaign's first ``n_q`` solved scenarios plus every
    relabel store given; scored (when ``validation_ds``) on the validation campaign's own
    (M, m) samples and out of bag, as a sweep cell is.  Returns (controller, samples)."""
    plant = get_model(train_ds.attrs["model"])
    spec = learner_spec(learner)
    options: dict[str, Any] = dict(targets=spec.target_kind, bins=plant.input_bins, past_inputs=spec.past_inputs)
    campaign = train_ds.sel(scenario=solved_ids(train_ds, n_q))
    union = derive_training_sets([campaign, *relabel_datasets], M, m, relabel_m=relabel_m, **options)
    validation = None
    if validation_ds is not None:
        held_out = derive_training_set(validation_ds, M, m, **options)
        validation = (held_out.features, held_out.targets)
    controller = fit_controller(
        union.features,
        union.targets,
        union.groups,
        M=M,
        input_lower=plant.input_lower,
        input_upper=plant.input_upper,
        learner=learner,
        bins=plant.input_bins,
        seed=seed,
        evaluate_splits=validation is not None,
        validation=validation,
    )
    return controller, len(union)


def _campaign_of(ds: xr.Dataset) -> dict:
    return json.loads(ds.attrs["campaign_config"])


def relabel_campaign(
    controller: FittedController,
    train_ds: xr.Dataset,
    *,
    round_index: int,
    cloud_size: int,
    switch_times: list[int],
    base_seed: int,
    description: str,
    warmup: Warmup = Warmup(),
    starts: str = "continuation_and_guesses",
) -> tuple[RelabelCampaignSpec, np.ndarray, np.ndarray]:
    """The relabel campaign of one round: ``controller`` in closed loop on a cloud drawn
    like ``train_ds``'s campaign (seed :func:`cloud_seed`), and the config naming the
    inputs it applied.  Returns (spec, applied inputs (C, N, n_u), closed-loop costs)."""
    campaign = {key: value for key, value in _campaign_of(train_ds).items() if key != "relabel"}
    cloud = CampaignSpec(**{**campaign, "seed": cloud_seed(base_seed, round_index), "n_scenarios": cloud_size})
    cloud = cloud.resolved()
    plant = cloud.plant
    draws = draw_scenarios(
        plant, cloud.seed, np.arange(cloud_size), nominal_w=cloud.nominal_w, w_sigma=cloud.grid.w_sigma
    )
    run = simulate_closed_loop(
        plant,
        controller,
        draws.x0,
        draws.w,
        M=controller.M,
        horizon=cloud.horizon,
        dt=cloud.dt,
        substeps=cloud.substeps,
        warmup=warmup,
        past_inputs=controller.past_inputs,
    )
    relabel = RelabelSpec(
        round=round_index,
        controller=description,
        cloud_size=cloud_size,
        switch_times=list(switch_times),
        applied_digest=applied_digest(run.u),
        starts=starts,
    )
    spec = RelabelCampaignSpec(
        **{**cloud.model_dump(), "n_scenarios": cloud_size * len(switch_times), "relabel": relabel}
    )
    return spec, run.u, run.cost


def validation_costs(
    controller: FittedController, ideal_ds: xr.Dataset, warmup: Warmup = Warmup()
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop cost of ``controller`` on the solved validation scenarios; returns
    (scenario ids, costs)."""
    ideal = ideal_ds.isel(scenario=np.flatnonzero(schema.solved_mask(ideal_ds["status"].values)))
    config = _campaign_of(ideal_ds)
    run = simulate_closed_loop(
        get_model(ideal_ds.attrs["model"]),
        controller,
        ideal["x0"].values,
        ideal["w"].values,
        M=controller.M,
        horizon=ideal.sizes["time"] - 1,
        dt=float(config["dt"]),
        substeps=int(config["substeps"]),
        warmup=warmup,
        past_inputs=controller.past_inputs,
    )
    return ideal["scenario"].values, run.cost
