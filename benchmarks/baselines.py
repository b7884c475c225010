"""Every controller of issue 8 on the same validation scenarios, in one closed loop:
what it knows, mean gap to J* [95 % CI], recovered advantage over the nominal replay,
wall time per control step (median / p99, measured in this run).

    .venv/bin/python benchmarks/baselines.py --stores DIR [--scenarios 10] [--every 10]
                                             [--M 4 --m 200 --learner rf_classifier]
    .venv/bin/python benchmarks/baselines.py --smoke   # a 30-step reactor, no stores

The controllers and their closed loop are the library's (closed_loop.baselines.run_baselines,
the same the reproduce flow's ``--baselines`` stage runs in chunks); this script runs
them in one process on one batch.

DIR holds the campaign stores of ``mpc-factory reproduce`` (train.zarr, ideal.zarr,
nominal.zarr).  The first ``--scenarios`` validation scenarios are used, in store
order (nothing is chosen by looking at results).  J* and the ideal / nominal inputs are
the stores' (no ideal or nominal NLP is solved here); the NMPCs solve on line.
Last line: the on-line cost ratio of the CE output NMPC to the learned feedback.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from closed_loop.baselines import REPLAY, LearnedFeedback, NmpcSettings, nmpc_machinery, run_baselines
from closed_loop.controllers import HorizonSolvers, solve_open_loop
from closed_loop.metrics import compare_controllers, comparison_table
from plants.model import get_model


def from_stores(directory: Path, n: int, M: int, m: int, learner: str, seed: int):
    import xarray as xr

    from storage import schema
    from tasks.baselines import feedback_names
    from tasks.evaluation import fit_on_store

    def open_store(name):
        return xr.open_zarr(str(directory / f"{name}.zarr"), zarr_format=3)

    ideal, nominal, train = open_store("ideal"), open_store("nominal"), open_store("train")
    if not np.array_equal(ideal["x0"].values, nominal["x0"].values):
        raise ValueError("nominal.zarr: its x0s are not the ideal validation campaign's")
    both = schema.usable_in_both(ideal["status"].values, nominal["status"].values)
    keep = np.flatnonzero(both)[:n]
    horizon = ideal.sizes["time"] - 1
    plant = get_model(ideal.attrs["model"])
    names = feedback_names(M, m)
    started = time.perf_counter()
    feedbacks = []
    for role, store, clock in (("learned", train, False), ("clocked", train, True), ("paper_nominal", nominal, False)):
        controller, _ = fit_on_store(store, M, m, learner, seed, evaluate_splits=False, clock=clock)
        feedbacks.append(LearnedFeedback(names[role], controller, M, past_inputs=controller.past_inputs, clock=clock))
    print(f"fitted three {learner} (M={M}, m={m}) in {time.perf_counter() - started:.1f} s")

    def sel(ds, var):
        return ds[var].values[keep]

    return (
        plant,
        horizon,
        sel(ideal, "x0"),
        sel(ideal, "w"),
        sel(ideal, "cost"),
        sel(ideal, "u")[:, :horizon],
        sel(nominal, "u")[:, :horizon],
        feedbacks,
        json.loads(ideal.attrs["campaign_config"]),
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--stores", type=Path)
    parser.add_argument("--scenarios", type=int, default=10)
    parser.add_argument("--every", type=int, default=10, help="K: NMPC re-solve period in steps")
    parser.add_argument("--M", type=int, default=4)
    parser.add_argument("--m", type=int, default=200)
    parser.add_argument("--learner", default="rf_classifier")
    parser.add_argument("--mode", default="per_horizon", choices=HorizonSolvers.MODES)
    parser.add_argument("--sigma-y", type=float, default=1e-3)
    parser.add_argument("--smoke", action="store_true")
    args = parser.parse_args()
    if args.smoke:
        from plants.sampling import draw_scenarios

        plant, horizon = get_model("parallel_reactor"), 30
        draws = draw_scenarios(plant, 101, range(3))
        x0, w = draws.x0, draws.w
        ideal_u, j_star = solve_open_loop(plant, x0, w, horizon=horizon, compile=False)
        nominal_u, _ = solve_open_loop(plant, x0, np.tile(plant.w_nominal, (3, 1)), horizon=horizon, compile=False)
        # A fixed threshold rule stands in for a learned window feedback.
        feedbacks = [LearnedFeedback("threshold rule", lambda f: np.where(f[:, -1:] > 0.1, 0.049, 0.449), 2)]
        compile_nlps, timing = False, {}
    else:
        if args.stores is None:
            parser.error("--stores DIR is needed (or --smoke)")
        (plant, horizon, x0, w, j_star, ideal_u, nominal_u, feedbacks, config) = from_stores(
            args.stores, args.scenarios, args.M, args.m, args.learner, 0
        )
        compile_nlps, timing = True, {"dt": float(config["dt"]), "substeps": int(config["substeps"])}
    settings = NmpcSettings(every=args.every, sigma_y=args.sigma_y, mode=args.mode, compile=compile_nlps)
    machinery = nmpc_machinery(plant, horizon, settings, **timing)
    print(f"built the NMPC NLP(s) ({args.mode}) and the estimator in {machinery.build_seconds:.1f} s")
    started = time.perf_counter()
    run = run_baselines(
        plant, x0, w, ideal_u, nominal_u, feedbacks, settings, horizon=horizon, machinery=machinery, **timing
    )
    results = run.results
    print(
        f"closed loop of {len(results)} controllers on {x0.shape[0]} scenarios: {time.perf_counter() - started:.1f} s"
    )
    drift = np.max(np.abs(results["ideal replay"].cost - j_star) / np.abs(j_star))
    print(f"ideal replay reproduces J* to {drift:.1e} (relative)")
    costs = {name: r.cost for name, r in results.items()}
    baselines = [REPLAY] + [f.name for f in feedbacks if "nominal" in f.name]
    comparisons = compare_controllers(costs, j_star, baselines=baselines)
    print(comparison_table(comparisons, j_star, headline=REPLAY, knows=run.knows(), step_times=run.step_times()))
    for kind, counts in (("failed_solves", run.failed_solves), ("failed_estimates", run.failed_estimates)):
        for name, per_scenario in counts.items():
            print(f"{name}: {kind} = {int(per_scenario.sum())}")
    ce, fb = run.step_times()[settings.nmpc_names()[1]], run.step_times()[feedbacks[0].name]
    print(
        f"on-line cost ratio (CE output NMPC / {feedbacks[0].name}), mean time per step: "
        f"{ce['mean_s'] / fb['mean_s']:.3g}"
    )


if __name__ == "__main__":
    main()
