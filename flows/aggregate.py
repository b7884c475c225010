"""The aggregate flow: on-policy data for the learned output feedback (DAgger), round by round.

Round 0 is the paper's learner, fitted on the training campaign.  Each round r >= 1
runs the previous round's controller in closed loop on a fresh cloud drawn like the
training campaign (its own seed, :func:`tasks.aggregating.cloud_seed`), solves the OCP
from the states it visited into a relabel store (one Dask task per chunk, the generate
flow's task), refits the learner on the campaign plus every relabel so far, and scores
it in closed loop on the validation cloud, which is never trained on.

Everything is a pure function of the config: the refit controllers are deterministic,
so a re-run finds each round's store with the same config (the same applied inputs)
and solves only its pending chunks: a killed round resumes.  Results: ``aggregate.zarr``
over (seed, round, scenario), ``aggregate.md`` with its figure, one artifact per round.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import xarray as xr
from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact
from pydantic import ConfigDict, Field

from closed_loop.feedback import Warmup
from closed_loop.metrics import gap_to_ideal, recovered_advantage
from flows.config import ClusterOptions
from flows.generate import ClusterStartup, largest_first
from flows.runs import label_this_run
from flows.sweep import LearnerName
from learning.learners import FittedController
from optimal_control.relabel import switch_schedule
from plants.model import get_model
from storage import schema
from storage.lease import StoreLease
from storage.store import TrajectoryStore
from tasks.aggregate_report import gap_figure, pooled_rounds, report_markdown, round_markdown
from tasks.aggregating import cloud_seed, fit_on_union, relabel_campaign, validation_costs
from tasks.evaluation import nominal_replay_costs
from tasks.prefect_tasks import ChunksFailed, solve_chunks_task
from tasks.sweeping import warmup_policy

RESULTS = "aggregate.zarr"
REPORT = "aggregate.md"
FIGURE = "aggregate_gap.png"


class AggregateConfig(ClusterOptions):
    """The campaign to start from, the validation cloud, and the rounds to run."""

    model_config = ConfigDict(extra="forbid")

    train_store: str = Field(..., min_length=1, description="Training campaign store (round 0's data).")
    ideal_store: str = Field(..., min_length=1, description="Validation campaign solved with the true w (J*).")
    nominal_store: str = Field(
        ..., min_length=1, description="The validation x0s solved with w = w0 (the nominal replay)."
    )
    out: str = Field(
        "runs/aggregate", min_length=1, description="Directory of the relabel stores, aggregate.zarr and aggregate.md."
    )
    M: Annotated[int, Field(ge=0)] | None = Field(None, description="Observation window M; empty: the plant's.")
    m: Annotated[int, Field(ge=1)] | None = Field(
        None, description="Samples per trajectory (and per relabel), m; empty: the plant's largest swept m."
    )
    n_q: Annotated[int, Field(ge=1)] | None = Field(
        None, description="Training scenarios of round 0 (the first n_q solved); empty: all solved."
    )
    learner: LearnerName | None = Field(
        None, description="Learner fitted every round; empty: the plant's (a classifier where it declares classes)."
    )
    seeds: list[Annotated[int, Field(ge=0)]] = Field(
        [0], min_length=1, description="Learner seeds: one chain of rounds each."
    )
    rounds: Annotated[int, Field(ge=0, le=50)] = Field(3, description="Relabel rounds after round 0.")
    cloud_size: Annotated[int, Field(ge=1, le=100_000)] = Field(
        50, description="Scenarios the controller runs on per round (each relabelled at every switch)."
    )
    switch_stride: Annotated[int, Field(ge=1)] = Field(25, description="Steps between switch times.")
    first_switch: Annotated[int, Field(ge=1)] | None = Field(None, description="First switch time; empty: the stride.")
    cloud_seed: Annotated[int, Field(ge=0, le=2**40)] = Field(
        0, description="Base of the relabel clouds' seeds (round r draws from its own stream)."
    )
    relabel_samples: Annotated[int, Field(ge=1)] | None = Field(
        None,
        description="Samples per relabel, from its switch time on; empty: m, as the paper harvests a "
        "trajectory (a small value keeps only the states near the controller's own).",
    )
    relabel_starts: Literal["continuation", "continuation_and_guesses"] = Field(
        "continuation_and_guesses",
        description="Starts of each relabel solve: the controller's own continuation, then the campaign's "
        "initial guesses (lowest cost wins), or the continuation only (half the time).",
    )
    chunk_size: Annotated[int, Field(ge=1)] = Field(8, description="Relabels per Dask task.")
    warmup: Literal["pad", "upper", "lower"] = Field(
        "pad", description="Input before M + 1 measurements exist (as in the sweep)."
    )


def with_plant_defaults(config: AggregateConfig, model_name: str) -> AggregateConfig:
    """``config`` with M, m and the learner the plant declares where they are empty."""
    plant = get_model(model_name)
    sizes = plant.study_sizes
    defaults = {"M": sizes.M, "m": max(sizes.m_values), "learner": plant.learner}
    return config.model_copy(update={k: v for k, v in defaults.items() if getattr(config, k) is None})


def _loaded(url: str) -> xr.Dataset:
    return TrajectoryStore(url).load()


def _round_record(j: np.ndarray, j_star: np.ndarray, j_replay: np.ndarray, j_round0: np.ndarray) -> dict[str, Any]:
    gap = gap_to_ideal(j, j_star)
    over_replay = recovered_advantage(j, j_replay, j_star, baseline="nominal replay")
    return {
        "mean_cost": float(np.mean(j)),
        "gap": gap.mean,
        "gap_ci": list(gap.ci),
        "advantage_over_replay": over_replay.ratio_of_means,
        "advantage_ci": list(over_replay.ci),
        "difference_to_replay": over_replay.difference,
        "difference_ci": list(over_replay.difference_ci),
        "gap_vs_round0": float(gap.mean / gap_to_ideal(j_round0, j_star).mean),
    }


#: What each (seed, round) of a run records besides its validation costs.
ROUND_TALLIES = (
    "samples",
    "relabel_solves",
    "relabel_solve_seconds",
    "relabel_failed",
    "fit_seconds",
    "round_seconds",
    "cloud_cost",
)


@dataclass
class _Run:
    """What every round of a run reads: its config, the campaigns and the validation cloud
    (the solved validation scenarios, their J* and nominal replay costs, and where the
    replay is finite), and the cluster, started on the first relabel that has chunks to solve."""

    config: AggregateConfig
    out: Path
    train: xr.Dataset
    ideal: xr.Dataset
    warmup: Warmup
    switch_times: list[int]
    scenarios: np.ndarray
    j_star: np.ndarray
    j_replay: np.ndarray
    usable: np.ndarray
    seeds: list[int]
    startup: ClusterStartup | None = None

    @property
    def n_rounds(self) -> int:
        return self.config.rounds + 1


@dataclass
class _Tally:
    """The run's numbers, (seed, round[, scenario]) arrays filled round by round: index
    ``[s, r]`` is round r of the s-th seed of ``_Run.seeds``."""

    costs: np.ndarray
    per_round: dict[str, np.ndarray]

    @classmethod
    def empty(cls, run: _Run) -> _Tally:
        shape = (len(run.seeds), run.n_rounds)
        return cls(
            costs=np.full((*shape, run.scenarios.size), np.nan),
            per_round={name: np.zeros(shape) for name in ROUND_TALLIES},
        )


def _check_cloud_seeds(config: AggregateConfig, train: xr.Dataset, ideal: xr.Dataset) -> None:
    taken = {
        int(json.loads(ds.attrs["campaign_config"])["seed"]): name
        for name, ds in (("training", train), ("validation", ideal))
    }
    for r in range(1, config.rounds + 1):
        clash = taken.get(cloud_seed(config.cloud_seed, r))
        if clash:
            raise ValueError(
                f"cloud_seed: round {r}'s relabel cloud would be the {clash} campaign's stream; pick another cloud_seed"
            )


def _prepare_run(config: AggregateConfig) -> _Run:
    """Load the campaigns, fill the plant's defaults and check the config against them."""
    out = Path(config.out)
    (out / "stores").mkdir(parents=True, exist_ok=True)
    train, ideal, nominal = _loaded(config.train_store), _loaded(config.ideal_store), _loaded(config.nominal_store)
    config = with_plant_defaults(config, train.attrs["model"])
    warmup = warmup_policy(config.warmup, train.attrs["model"])
    switch_times = switch_schedule(train.sizes["time"] - 1, config.switch_stride, config.first_switch)
    _check_cloud_seeds(config, train, ideal)
    solved = schema.solved_mask(ideal["status"].values)
    scenarios = ideal["scenario"].values[solved]
    j_replay = nominal_replay_costs(ideal, nominal, scenarios)
    return _Run(
        config=config,
        out=out,
        train=train,
        ideal=ideal,
        warmup=warmup,
        switch_times=switch_times,
        scenarios=scenarios,
        j_star=ideal["cost"].values[solved],
        j_replay=j_replay,
        usable=np.isfinite(j_replay),
        seeds=sorted(set(config.seeds)),
    )


def _solve_relabels(store: TrajectoryStore, run: _Run) -> None:
    """Solve the store's pending chunks on the run's cluster (started on first need)."""
    pending = largest_first(store, store.pending_chunks())
    if not pending:
        return
    if run.startup is None:
        run.startup = ClusterStartup(run.config, store.spec.to_json())
    run.startup.wait()
    with run.startup.as_current():
        try:
            solve_chunks_task(store.url, pending)
        except ChunksFailed as error:
            raise RuntimeError(
                f"relabel chunks {sorted(error.failed)} of {store.url} failed after retries; "
                "the others are written, re-run the same config to resume"
            ) from None


def _relabel_round(run: _Run, tally: _Tally, controller: FittedController, s: int, r: int) -> xr.Dataset:
    """Round ``r`` >= 1 of seed index ``s``: run ``controller`` (round r - 1's) on the
    round's cloud and solve the states it visited into the round's relabel store."""
    config, seed = run.config, run.seeds[s]
    description = (
        f"{config.learner} M={config.M} m={config.m} seed={seed} trained on the campaign and relabel rounds 1..{r - 1}"
    )
    spec, applied, cloud_costs = relabel_campaign(
        controller,
        run.train,
        round_index=r,
        cloud_size=config.cloud_size,
        switch_times=run.switch_times,
        base_seed=config.cloud_seed,
        description=description,
        warmup=run.warmup,
        starts=config.relabel_starts,
    )
    tally.per_round["cloud_cost"][s, r] = float(np.mean(cloud_costs))
    url = str(run.out / "stores" / f"seed{seed}" / f"round{r}.zarr")
    lease = StoreLease(url, None).acquire()
    try:
        store = TrajectoryStore.open_or_create(url, spec, config.chunk_size, applied=applied)
        _solve_relabels(store, run)
    finally:
        lease.release()
    relabel = _loaded(url)
    status = relabel["status"].values
    tally.per_round["relabel_solves"][s, r] = status.size
    tally.per_round["relabel_failed"][s, r] = int(np.sum(status == schema.FAILED))
    tally.per_round["relabel_solve_seconds"][s, r] = float(np.nansum(relabel["solve_time"].values))
    return relabel


def _fit_and_score(run: _Run, tally: _Tally, relabels: list[xr.Dataset], s: int, r: int) -> FittedController:
    """Round ``r``'s controller, fitted on the campaign and ``relabels``, and its
    closed-loop costs on the validation cloud."""
    config = run.config
    fit_started = time.perf_counter()
    controller, n_samples = fit_on_union(
        run.train,
        relabels,
        M=config.M,
        m=config.m,
        learner=config.learner,
        seed=run.seeds[s],
        n_q=config.n_q,
        relabel_m=config.relabel_samples,
    )
    tally.per_round["fit_seconds"][s, r] = time.perf_counter() - fit_started
    tally.per_round["samples"][s, r] = n_samples
    _, tally.costs[s, r] = validation_costs(controller, run.ideal, run.warmup)
    return controller


def _report_round(run: _Run, tally: _Tally, s: int, r: int) -> dict[str, Any]:
    """Round ``r``'s record, logged and published as an artifact."""
    usable, seed = run.usable, run.seeds[s]
    costs = tally.costs[s]
    record = {
        "seed": seed,
        "round": r,
        "samples": int(tally.per_round["samples"][s, r]),
        "relabel_solves": int(tally.per_round["relabel_solves"][s, r]),
        **_round_record(costs[r][usable], run.j_star[usable], run.j_replay[usable], costs[0][usable]),
    }
    get_run_logger().info(
        "seed %d round %d: %d samples, mean J %.4f, gap to J* %.2f %% [%.2f, %.2f]",
        seed,
        r,
        record["samples"],
        record["mean_cost"],
        100 * record["gap"],
        100 * record["gap_ci"][0],
        100 * record["gap_ci"][1],
    )
    create_markdown_artifact(
        key=f"aggregate-seed{seed}-round{r}",
        markdown=round_markdown(record),
        description=f"Aggregation seed {seed}, round {r}",
    )
    return record


def _chain_of_rounds(run: _Run, tally: _Tally, s: int) -> list[dict[str, Any]]:
    """Every round of seed index ``s``: round 0 on the campaign, then each round on the
    relabels of the ones before it."""
    relabels: list[xr.Dataset] = []
    controller: FittedController | None = None
    records = []
    for r in range(run.n_rounds):
        round_started = time.perf_counter()
        if r > 0:
            assert controller is not None  # round r - 1's
            relabels.append(_relabel_round(run, tally, controller, s, r))
        controller = _fit_and_score(run, tally, relabels, s, r)
        tally.per_round["round_seconds"][s, r] = time.perf_counter() - round_started
        records.append(_report_round(run, tally, s, r))
    return records


def _results_dataset(run: _Run, tally: _Tally) -> xr.Dataset:
    results = xr.Dataset(
        {
            "cost": (("seed", "round", "scenario"), tally.costs),
            "ideal_cost": ("scenario", run.j_star),
            "replay_cost": ("scenario", run.j_replay),
            **{name: (("seed", "round"), values) for name, values in tally.per_round.items()},
        },
        coords={"seed": run.seeds, "round": np.arange(run.n_rounds), "scenario": run.scenarios},
        attrs={"config": run.config.model_dump_json(), "switch_times": json.dumps(run.switch_times)},
    )
    results["cost"].attrs.update(long_name="closed-loop cost of the learned feedback on the validation cloud")
    results["replay_cost"].attrs.update(long_name="nominal open-loop replay (knows x0, w0)")
    return results


@flow(
    name="aggregate",
    description="On-policy data (DAgger): relabel the states the learned feedback visits, "
    "refit on the union, evaluate on the validation cloud; resumes.",
    validate_parameters=True,
)
def aggregate(config: AggregateConfig) -> dict[str, Any]:
    label_this_run()
    started = time.perf_counter()
    run = _prepare_run(config)
    tally = _Tally.empty(run)
    records: list[dict] = []
    try:
        for s in range(len(run.seeds)):
            records += _chain_of_rounds(run, tally, s)
    finally:
        if run.startup is not None:
            run.startup.close()
    results = _results_dataset(run, tally)
    results.to_zarr(run.out / RESULTS, mode="w", zarr_format=3)
    pooled = pooled_rounds(results)
    report = run.out / REPORT
    report.write_text(report_markdown(results, pooled, figure=gap_figure(pooled, run.out / FIGURE)))
    return {
        "results": str(run.out / RESULTS),
        "report": str(report),
        "rounds": pooled,
        "records": records,
        "wall_time": time.perf_counter() - started,
    }
