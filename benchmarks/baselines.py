"""Every controller of issue 8 on the same validation scenarios, in one closed loop:
what it knows, mean gap to J* [95 % CI], recovered advantage over the nominal replay,
wall time per control step (median / p99, measured in this run).

    .venv/bin/python benchmarks/baselines.py --stores DIR [--scenarios 10] [--every 10]
                                             [--M 4 --m 200 --learner rf_classifier]
    .venv/bin/python benchmarks/baselines.py --smoke   # a 30-step reactor, no stores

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

from control.controllers import (  # noqa: E402
    CertaintyEquivalenceNmpc, HorizonSolvers, Knowledge, OpenLoopReplay, ShrinkingHorizonNmpc,
    WindowFeedback, simulate_controllers, solve_open_loop,
)
from control.estimation import FullInformationEstimator  # noqa: E402
from control.metrics import compare_controllers, comparison_table  # noqa: E402
from control.model import get_model  # noqa: E402

REPLAY = "nominal replay"


def fit_with_clock(train, plant, M: int, m: int, learner: str, seed: int):
    """The same learner on the same samples with the time index k as one more feature
    (what :class:`WindowFeedback` with ``clock=True`` feeds it)."""
    from learning.learners import fit_controller, learner_spec
    from storage.training import derive_training_set

    spec = learner_spec(learner)
    data = derive_training_set(train, M, m, targets=spec.target_kind, bins=plant.input_bins,
                               past_inputs=spec.past_inputs)
    features = np.concatenate([data.features, data.k[:, None].astype(float)], axis=1)
    return fit_controller(features, data.targets, data.scenario, M=M, input_lower=plant.input_lower,
                          input_upper=plant.input_upper, learner=learner, bins=plant.input_bins, seed=seed,
                          evaluate_splits=False)


def from_stores(directory: Path, n: int, M: int, m: int, learner: str, seed: int):
    import xarray as xr

    from storage import schema
    from tasks.evaluation import fit_on_store

    open_store = lambda name: xr.open_zarr(str(directory / f"{name}.zarr"), zarr_format=3)  # noqa: E731
    ideal, nominal, train = open_store("ideal"), open_store("nominal"), open_store("train")
    if not np.array_equal(ideal["x0"].values, nominal["x0"].values):
        raise ValueError("nominal.zarr: its x0s are not the ideal validation campaign's")
    both = np.isin(ideal["status"].values, schema.SOLVED_CODES) & np.isin(nominal["status"].values, schema.SOLVED_CODES)
    keep = np.flatnonzero(both)[:n]
    horizon = ideal.sizes["time"] - 1
    plant = get_model(ideal.attrs["model"])
    started = time.perf_counter()
    learned, _ = fit_on_store(train, M, m, learner, seed, evaluate_splits=False)
    paper_nominal, _ = fit_on_store(nominal, M, m, learner, seed, evaluate_splits=False)
    clocked = fit_with_clock(train, plant, M, m, learner, seed)
    print(f"fitted three {learner} (M={M}, m={m}) in {time.perf_counter() - started:.1f} s")
    sel = lambda ds, var: ds[var].values[keep]  # noqa: E731
    return (plant, horizon, sel(ideal, "x0"), sel(ideal, "w"), sel(ideal, "cost"),
            sel(ideal, "u")[:, :horizon], sel(nominal, "u")[:, :horizon], learned, paper_nominal, clocked,
            json.loads(ideal.attrs["campaign_config"]))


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
    feedbacks = []
    if args.smoke:
        from control.sampling import draw_scenarios
        plant, horizon = get_model("parallel_reactor"), 30
        draws = draw_scenarios(plant, 101, range(3))
        x0, w = draws.x0, draws.w
        ideal_u, j_star = solve_open_loop(plant, x0, w, horizon=horizon, compile=False)
        nominal_u, _ = solve_open_loop(plant, x0, np.tile(plant.w_nominal, (3, 1)), horizon=horizon, compile=False)
        # A fixed threshold rule stands in for a learned window feedback.
        feedbacks.append(WindowFeedback("threshold rule", lambda f: np.where(f[:, -1:] > 0.1, 0.049, 0.449), 2))
        compile_nlps = False
    else:
        if args.stores is None:
            parser.error("--stores DIR is needed (or --smoke)")
        (plant, horizon, x0, w, j_star, ideal_u, nominal_u, learned, paper_nominal, clocked,
         config) = from_stores(args.stores, args.scenarios, args.M, args.m, args.learner, 0)
        if config.get("substeps", plant.substeps) != plant.substeps or config.get("dt", plant.dt) != plant.dt:
            raise ValueError("stores: dt / substeps differ from the model's; not supported here")
        feedbacks.append(WindowFeedback(f"learned (M={args.M}, m={args.m})", learned, args.M,
                                        past_inputs=learned.past_inputs))
        feedbacks.append(WindowFeedback(f"learned + clock k (M={args.M}, m={args.m})", clocked, args.M,
                                        past_inputs=clocked.past_inputs, clock=True))
        feedbacks.append(WindowFeedback("paper's nominal learner", paper_nominal, args.M,
                                        past_inputs=paper_nominal.past_inputs))
        compile_nlps = True
    solvers = HorizonSolvers(plant, horizon, mode=args.mode, compile=compile_nlps)
    estimator = FullInformationEstimator(plant, horizon, sigma_y=args.sigma_y, compile=compile_nlps)
    started = time.perf_counter()
    for remaining in range(horizon, 0, -args.every):  # builds before the timed run
        solvers.solver(remaining)
    print(f"built {len(solvers._solvers)} NMPC NLP(s) ({args.mode}) in {time.perf_counter() - started:.1f} s")
    controllers = [
        OpenLoopReplay("ideal replay", ideal_u, Knowledge(x0=True, w=True)),
        OpenLoopReplay(REPLAY, nominal_u, Knowledge(x0=True)),
        ShrinkingHorizonNmpc(solvers, every=args.every),
        CertaintyEquivalenceNmpc(solvers, estimator, every=args.every),
        *feedbacks,
    ]
    started = time.perf_counter()
    results = simulate_controllers(plant, controllers, x0, w, horizon=horizon)
    print(f"closed loop of {len(controllers)} controllers on {x0.shape[0]} scenarios: "
          f"{time.perf_counter() - started:.1f} s")
    drift = np.max(np.abs(results["ideal replay"].cost - j_star) / np.abs(j_star))
    print(f"ideal replay reproduces J* to {drift:.1e} (relative)")
    costs = {name: r.cost for name, r in results.items()}
    baselines = [REPLAY] + [f.name for f in feedbacks if "nominal" in f.name]
    comparisons = compare_controllers(costs, j_star, baselines=baselines)
    print(comparison_table(comparisons, j_star, headline=REPLAY,
                           knows={n: r.knows.label() for n, r in results.items()},
                           step_times={n: r.step_time() for n, r in results.items()}))
    for c in controllers:
        for attribute in ("failed_solves", "failed_estimates"):
            if hasattr(c, attribute):
                print(f"{c.name}: {attribute} = {getattr(c, attribute)}")
    ce, fb = results[controllers[3].name].step_time(), results[feedbacks[0].name].step_time()
    print(f"on-line cost ratio (CE output NMPC / {feedbacks[0].name}), mean time per step: "
          f"{ce['mean_s'] / fb['mean_s']:.3g}")


if __name__ == "__main__":
    main()
