"""The main job: reproduce the paper's section IV end to end.

``reproduce(scale, out)`` runs the training campaign (sampled w), the ideal
validation campaign (a new cloud, true w) and the nominal one (the same x0s, w = w0)
through the generate flow, sweeps m at M = 10 through the sweep flow (no NLP),
writes ``out/report.md`` with the paper's figures and comparison (and the dashboard's
views beside it, ``out/report.html``, one self-contained page), and exports the
fitted controllers (skops + JSON, see learning.export) to ``out/controllers/``.

Scales: ``quick`` (minutes on 2 cores, the README's first command) and ``paper``
(n_q = 500, n_v = 100 as in the paper).

With ``baselines`` (CLI ``--baselines``, off by default: its NMPCs solve on line) the
baselines flow then runs every controller of closed_loop.controllers on the validation
cloud, chunks of scenarios over the run's cluster, and the report gains one table and
one figure of all of them (issue 8).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, Literal

import dask
import xarray as xr
from distributed import LocalCluster
from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact
from pydantic import ConfigDict, Field, field_validator, model_validator

from flows.baselines import BaselinesConfig
from flows.baselines import baselines as baselines_flow
from flows.certify_config import TRAIN_SEED, VALIDATION_SEED
from flows.config import ClusterOptions, GenerateConfig
from flows.generate import generate, local_cluster_settings, stage_started
from flows.runs import label_this_run
from flows.sweep import SweepConfig, sweep
from learning.learners import PolicyDesign
from plants.model import get_model, trust_model
from storage import schema
from storage.baselines import open_baselines
from storage.store import TrajectoryStore, load_here
from tasks import report
from tasks.deployable import NAME as DEPLOYABLE
from tasks.deployable import build_deployable, deployable_markdown
from tasks.evaluation import nominal_replay_costs

# The scenario counts, M and the swept m are the plant's (PlantModel.sizes: the reactor's
# quick n_q 200, n_v 60 keep the ratio-of-means recovered advantage at m = 200 within
# +-10 points, 65.0 % [56.7, 71.7]; 50 / 20 gave -33 % ... 55 %); a scale adds these.
SCALES: dict[str, dict[str, Any]] = {
    "quick": {"seeds": [0], "chunk_size": 5},
    "paper": {"seeds": [0, 1, 2], "chunk_size": 10},
}
CONFUSION_M = (10, 100, 200)


class ReproduceConfig(ClusterOptions):
    """The paper's pipeline at one scale, written under ``out``."""

    model_config = ConfigDict(extra="forbid")

    scale: Literal["quick", "paper"] = Field(
        "quick", description="quick: minutes on 2 cores; paper: the paper's sizes (the reactor: n_q 500, n_v 100)."
    )
    out: str = Field("runs/reproduce", min_length=1, description="Output directory (stores, results, report).")
    model: str = Field(
        "parallel_reactor",
        description="Plant model: a registered name (parallel_reactor, cstr, van_der_pol, ...) or your own "
        "module:attr; its sizes (scenarios per scale, M, the swept m) are the defaults below.",
    )
    horizon: int | None = Field(None, ge=1, description="Horizon N; empty: the model's.")
    M: int | None = Field(None, ge=0, description="Observation window M; empty: the plant's (the reactor: 10).")
    m_values: list[Annotated[int, Field(ge=1)]] | None = Field(
        None,
        min_length=1,
        description="Receding moves m to sweep; empty: the plant's (the reactor: 10, 50, 100, 150, 200).",
    )
    n_q: int | None = Field(None, ge=2, description="Training scenarios; empty: the plant's at this scale.")
    n_v: int | None = Field(None, ge=2, description="Validation scenarios; empty: the plant's at this scale.")
    baselines: bool = Field(
        False,
        description="Also run every controller (nominal replay, nominal and certainty-equivalence output "
        "NMPC, learned feedback with and without the clock k, the paper's nominal learner) on "
        "the validation cloud and report them; the NMPCs solve on line (paper scale: tens of "
        "minutes per worker).",
    )
    baselines_every: int = Field(10, ge=1, description="K: steps between the baselines' NMPC re-solves.")
    dropout_rate: float = Field(
        0.0,
        ge=0,
        le=0.5,
        description="With the baselines: also every controller that reads outputs with each reading lost at "
        "this rate (held), one more table in the report; 0: not run.",
    )
    deployable_classes: bool = Field(
        False,
        description="Snap the deployable controller's inputs to the plant's input classes, per input (its "
        "bang-bang values); off: it regresses u, the design chosen on the reactor's selection cloud.",
    )

    @field_validator("model")
    @classmethod
    def _model_loads(cls, name: str) -> str:
        # The user named it: trusted, and a wrong plant is refused here, before any solve.
        trust_model(name)
        get_model(name)
        return name

    @model_validator(mode="after")
    def _dropouts_need_the_baselines(self) -> ReproduceConfig:
        if self.dropout_rate > 0 and not self.baselines:
            raise ValueError(
                f"dropout_rate: {self.dropout_rate:g} runs the baselines' controllers under dropouts; "
                "add --baselines (baselines: true), or leave it 0"
            )
        return self

    def with_plant_sizes(self) -> ReproduceConfig:
        """This config with the plant's sizes where it leaves them empty."""
        sizes = get_model(self.model).study_sizes
        n_q, n_v = sizes.scenarios(self.scale)
        defaults = {"M": sizes.M, "m_values": list(sizes.m_values), "n_q": n_q, "n_v": n_v}
        return self.model_copy(update={k: v for k, v in defaults.items() if getattr(self, k) is None})


def _campaign(config: ReproduceConfig, name: str, n: int, seed: int, nominal_w: bool = False) -> GenerateConfig:
    return GenerateConfig(
        model=config.model,
        n_scenarios=n,
        seed=seed,
        nominal_w=nominal_w,
        horizon=config.horizon,
        store=str(Path(config.out) / "stores" / f"{name}.zarr"),
        chunk_size=SCALES[config.scale]["chunk_size"],
        dask_address=config.dask_address,
    )


_LEARNER_WORDS = {
    "rf_classifier": "RandomForestClassifier(max_leaf_nodes=500)",
    "rf_regressor": "RandomForestRegressor(max_leaf_nodes=500)",
}


def _confusion_ms(ms: list[int]) -> list[int]:
    """The paper's m = 10, 100, 200 when swept; else the smallest, middle and largest."""
    chosen = [m for m in CONFUSION_M if m in ms]
    return chosen if chosen else sorted({ms[0], ms[len(ms) // 2], ms[-1]})


def _replay_section(stores: dict, results_ds: xr.Dataset) -> list[str]:
    """The report's section on the nominal open-loop replay (it needs the validation stores; no NLP is solved)."""
    j_replay = nominal_replay_costs(
        TrajectoryStore(stores["ideal"]).load(),
        TrajectoryStore(stores["nominal"]).load(),
        results_ds["validation_scenario"].values,
    )
    return [
        "",
        "## Beside the paper: the nominal open-loop replay",
        "",
        "The nominal replay applies each validation x0's open-loop optimum under w0 (the nominal",
        "store) blindly to the true plant: it knows x0, which an output feedback does not.  Gaps",
        "are (J - J*) / |J*| per scenario; the recovered advantage is the ratio of means against the",
        "replay (100 %: all of what knowing w adds to it, < 0: worse than it).  The NMPC baselines",
        "and the time per control step: `mpc-factory reproduce --baselines` (the next section).",
        "",
        report.baselines_markdown(results_ds, j_replay),
    ]


def _controllers_section(baselines_url: str, figures: Path, names: dict) -> list[str]:
    """The report's section on every controller of the baselines stage, with its figures (added to ``names``)."""
    every = open_baselines(baselines_url)
    names["controllers"] = report.controllers_figure(every, figures / "controllers.png")
    names["gap_time"] = report.gap_time_figure(every, figures / "gap_time.png")
    return [
        "",
        "## Every controller on the validation cloud",
        "",
        f"All controllers in one closed loop on {every.sizes['validation_scenario']} validation scenarios "
        "(those solved in both the ideal and the nominal",
        "campaign), run in chunks over the cluster (`flows/baselines.py`); J* and the replayed inputs are the",
        "stores'; the NMPCs solve on line.  Gaps are (J - J*) / |J*| per scenario; the recovered advantage",
        "is the ratio of means against the nominal replay.  Time per step: for batched controllers (replays,",
        "forests) one call for a chunk's scenarios divided by their number; for the NMPCs each scenario's own",
        "solve (and estimate).  Nothing was tuned on the validation cloud.",
        "",
        report.controllers_markdown(every),
        "",
        f"![every controller](figures/{names['controllers']})",
        f"![gap to J* against on-line time](figures/{names['gap_time']})",
    ]


def _title(config: ReproduceConfig, paper: bool) -> str:
    if paper:
        return f"# Reproduction of Alamir's section IV ({config.scale} scale, model {config.model})"
    return f"# Alamir's heuristic on {config.model} ({config.scale} scale; the paper's figures are for its reactor)"


def write_report(
    out: Path,
    config: ReproduceConfig,
    train_url: str,
    results: dict,
    timings: dict,
    stores: dict | None = None,
    baselines_url: str | None = None,
    deployable: dict | None = None,
) -> Path:
    train = TrajectoryStore(train_url).load()
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    results_ds = load_here(xr.open_zarr(results["results"]))
    first_seed = min(record["cell"]["seed"] for record in results["records"])
    by_m = {r["cell"]["m"]: r for r in results["records"] if r["cell"]["seed"] == first_seed}
    names = {
        "dispersion": report.parameter_dispersion(train, figures / "parameter_dispersion.png"),
        "solve_times": report.solve_time_cdf(train, figures / "solve_time_cdf.png"),
        "inputs": report.optimal_input_histogram(train, figures / "optimal_inputs.png"),
        "closed_loop": report.closed_loop_comparison(
            results_ds, figures / "closed_loop.png", paper=config.model == "parallel_reactor"
        ),
    }
    # A regressor (a plant without input classes) has no confusion matrix.
    if all(record.get("confusion") for record in by_m.values()):
        names["confusion"] = report.confusion_matrices(
            {m: by_m[m] for m in _confusion_ms(sorted(by_m))}, figures / "confusion_matrices.png"
        )
    learners = sorted({str(record["cell"]["learner"]) for record in results["records"]})
    rows = report.comparison_rows(results_ds)
    paper = config.model == "parallel_reactor"
    table = "\n".join([report.comparison_markdown(rows, paper=paper), "", *report.comparison_notes(rows)])
    baselines = _replay_section(stores, results_ds) if stores else []
    controllers = _controllers_section(baselines_url, figures, names) if baselines_url else []
    text = "\n".join(
        [
            _title(config, paper),
            "",
            f"Training campaign: {train.sizes['scenario']} scenarios; validation cloud: "
            f"{results_ds.sizes['validation_scenario']} scenarios; M = {config.M}; learner "
            f"{', '.join(_LEARNER_WORDS.get(name, name) for name in learners)}; "
            f"seeds {[int(s) for s in results_ds['seed'].values]}.",
            "",
            "Gains are relative to the nominal controller, per scenario, averaged; the recovered advantage",
            "is the paper's reading mean(gain learned) / mean(gain ideal) with a bootstrap 95 % interval;",
            "the ratio of means and the median per scenario are the robust readings.",
            "",
            table,
            *baselines,
            "",
            *(deployable_markdown(deployable) if deployable else []),
            *controllers,
            "",
            "Timings [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()),
            "",
            f"![parameter dispersion](figures/{names['dispersion']})",
            f"![solve times](figures/{names['solve_times']})",
            f"![optimal inputs](figures/{names['inputs']})",
            *([f"![confusion matrices](figures/{names['confusion']})"] if "confusion" in names else []),
            f"![closed loop](figures/{names['closed_loop']})",
            "",
            "Controllers: `controllers/m<m>/` (the paper's) and `controllers/deployable/` (model.skops +",
            "controller.json; load with `learning.export.load_controller`, run with",
            "`learning.export.OutputFeedback`).",
        ]
    )
    path = out / "report.md"
    path.write_text(text)
    return path


@contextmanager
def shared_cluster(config: ClusterOptions) -> Iterator[str]:
    """The given scheduler, or one LocalCluster shared by every subflow of the run
    (starting worker processes costs seconds; four subflows should pay it once)."""
    if config.dask_address:
        yield config.dask_address
        return
    if config.cluster is not None:
        from flows.slurm import slurm_cluster

        with slurm_cluster(config.cluster) as address:
            yield address
        return
    # generate's settings: forkserver workers that have imported the solving code once,
    # a next chunk handed out only to a free worker; forked workers get today's environment.
    with (
        dask.config.set(local_cluster_settings()),
        LocalCluster(
            n_workers=config.n_workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address="127.0.0.1:0",
            env=dict(os.environ),
        ) as cluster,
    ):
        yield cluster.scheduler_address


@flow(
    name="reproduce",
    description="The paper's pipeline end to end: campaigns, sweep over m, report.",
    validate_parameters=True,
)
def reproduce(config: ReproduceConfig) -> dict[str, Any]:
    label_this_run()
    config = config.with_plant_sizes()
    with shared_cluster(config) as address:
        return _reproduce(config.model_copy(update={"dask_address": address, "workers": None, "cluster": None}))


def _campaigns(config: ReproduceConfig, timings: dict) -> dict[str, str]:
    """The training campaign and the validation cloud (ideal and nominal) generated: their store URLs."""
    stores = {}
    for name, n, seed, nominal in (
        ("train", config.n_q, TRAIN_SEED, False),
        ("ideal", config.n_v, VALIDATION_SEED, False),
        ("nominal", config.n_v, VALIDATION_SEED, True),
    ):
        started = time.perf_counter()
        campaign = _campaign(config, name, n, seed, nominal)
        generate(campaign)
        stores[name] = campaign.store
        timings[f"generate {name}"] = time.perf_counter() - started
    return stores


def _paper_sweep(config: ReproduceConfig, stores: dict, out: Path, seeds: list[int]) -> dict:
    return sweep(
        SweepConfig(
            train_store=stores["train"],
            ideal_store=stores["ideal"],
            nominal_store=stores["nominal"],
            results=str(out / "results"),
            M=[config.M],
            m=config.m_values,
            seeds=seeds,
            dask_address=config.dask_address,
            # the first seed's cells export the controllers their closed loops ran
            export_controllers=str(out / "controllers"),
        )
    )


def _every_controller(config: ReproduceConfig, stores: dict, out: Path, scale: dict) -> str:
    """The baselines stage on the validation cloud: its results' URL."""
    return baselines_flow(
        BaselinesConfig(
            train_store=stores["train"],
            ideal_store=stores["ideal"],
            nominal_store=stores["nominal"],
            out=str(out / "baselines"),
            M=config.M,
            m=max(config.m_values),
            seed=min(scale["seeds"]),
            every=config.baselines_every,
            dropout_rate=config.dropout_rate,
            deployable_classes=config.deployable_classes,
            chunk_size=scale["chunk_size"],
            dask_address=config.dask_address,
        )
    )["results"]


def _reproduce(config: ReproduceConfig) -> dict[str, Any]:
    logger = get_run_logger()
    scale = SCALES[config.scale]
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    stores = _campaigns(config, timings)
    started = time.perf_counter()
    results = _paper_sweep(config, stores, out, scale["seeds"])
    timings["sweep"] = time.perf_counter() - started
    started = time.perf_counter()
    stage_started("deployable controller")
    deployable = build_deployable(
        stores["train"],
        stores["ideal"],
        stores["nominal"],
        out / "controllers" / DEPLOYABLE,
        design=PolicyDesign(classes=config.deployable_classes),
        seed=min(scale["seeds"]),
    )
    timings["deployable"] = time.perf_counter() - started
    (out / schema.DEPLOYABLE_SUMMARY).write_text(json.dumps(deployable, indent=2))  # for the dashboard
    baselines_url = None
    if config.baselines:
        started = time.perf_counter()
        baselines_url = _every_controller(config, stores, out, scale)
        timings["baselines"] = time.perf_counter() - started
    stage_started("report and dashboard export")
    path = write_report(
        out,
        config,
        stores["train"],
        results,
        timings,
        stores=stores,
        baselines_url=baselines_url,
        deployable=deployable,
    )
    from dashboards.app import export_html  # Panel loads only here

    export_html(out / "report.html", str(out), store="stores/train.zarr", results="results")
    create_markdown_artifact(
        markdown=path.read_text(), key="reproduce-report", description=f"Reproduction report in {path}"
    )
    logger.info("report written to %s", path)
    rows = report.comparison_rows(load_here(xr.open_zarr(results["results"])))
    return {
        "report": str(path),
        "results": results["results"],
        "rows": rows,
        "timings": timings,
        "stores": stores,
        "baselines": baselines_url,
        "deployable": deployable,
    }
