"""The deployable output feedback against every other controller, on one cloud.

Fits the controllers of the baselines stage (tasks.baselines.fit_feedbacks: the paper's
window forest, its clocked variant, the paper's nominal learner, and the deployable
policy on a Kalman estimate with its oracle), runs all of them with the replays and both
NMPCs in one closed loop (closed_loop.baselines.run_baselines) on the cloud, with or
without output noise, and prints one row per controller: mean gap to J* [bootstrap 95 %
interval], mean J_replay - mean J [95 % interval] (above 0: beats the nominal replay) and
the on-line time per step.  Then the deployable controller is stepped through the
exported runtime (learning.export.OutputFeedback), one scenario at a time as a plant
would call it, and its mean time per step is set against the CE output NMPC's of the
same run (the ratio).

    python benchmarks/deployable.py --train runs/reproduce/stores/train.zarr \\
        --ideal runs/reproduce/stores/ideal.zarr --nominal runs/reproduce/stores/nominal.zarr \\
        [--output-noise 0.005] [--no-nmpc] [--n-train 500] [--out runs/deployable]
    python benchmarks/deployable.py --smoke   # tiny van der Pol stores made here (M 2, m 6)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from closed_loop.baselines import REPLAY, NmpcSettings, run_baselines
from closed_loop.feedback import output_noise
from closed_loop.metrics import bootstrap_indices, gap_to_ideal
from learning.export import load_controller
from learning.learners import deployable_anchor_sigma
from plants.model import get_model
from storage.store import TrajectoryStore, load_here
from tasks.baselines import fit_feedbacks, learned_feedback, usable_scenarios
from tasks.deployable import runtime_step_seconds


def _interval(values: np.ndarray, indices: np.ndarray) -> tuple[float, float]:
    low, high = np.percentile(values[indices].mean(axis=1), [2.5, 97.5])
    return float(low), float(high)


def _truncated_store(url: str, n: int | None, directory: Path) -> str:
    """The first n scenarios of a store as a store of their own (the fit reads whole stores)."""
    if n is None:
        return url
    ds = load_here(TrajectoryStore(url).dataset()).isel(scenario=slice(0, n))
    path = directory / f"train_first_{n}.zarr"
    if not path.exists():
        ds.to_zarr(path, mode="w", consolidated=False)
    return str(path)


def _arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train")
    parser.add_argument("--ideal")
    parser.add_argument("--nominal")
    parser.add_argument("--smoke", action="store_true", help="tiny van der Pol stores made here (M 2, m 6)")
    parser.add_argument("--n-train", type=int, default=None, help="first n training scenarios (default: all)")
    parser.add_argument("--n-scenarios", type=int, default=None, help="first n validation scenarios")
    parser.add_argument("--output-noise", type=float, default=0.0, help="sigma_y of the measurement noise")
    parser.add_argument("--noise-seed", type=int, default=0)
    parser.add_argument("--kalman-sigma-y", type=float, default=0.05, help="the filter's assumed output noise")
    parser.add_argument("--every", type=int, default=10, help="K of both NMPCs")
    parser.add_argument("--no-nmpc", action="store_true", help="skip the NMPCs (minutes per cloud)")
    parser.add_argument("--runtime-scenarios", type=int, default=10)
    parser.add_argument("--out", default=None, help="directory of the fitted controllers (default: temporary)")
    parser.add_argument("--json", default=None, help="write the rows as JSON here")
    args = parser.parse_args()
    if not args.smoke and None in (args.train, args.ideal, args.nominal):
        parser.error("--train, --ideal and --nominal are needed unless --smoke")
    return args


def _closed_loops(args: argparse.Namespace, manifest: dict, settings: NmpcSettings):
    """Every controller of the manifest, the replays and (unless --no-nmpc) both NMPCs on the cloud."""
    scenarios = usable_scenarios(args.ideal, args.nominal)[: args.n_scenarios]
    ideal = load_here(TrajectoryStore(args.ideal).dataset()).sel(scenario=scenarios)
    nominal = load_here(TrajectoryStore(args.nominal).dataset()).sel(scenario=scenarios)
    plant = get_model(ideal.attrs["model"])
    horizon = ideal.sizes["time"] - 1
    noise = (
        output_noise(args.output_noise, args.noise_seed, scenarios, horizon, plant.n_y)
        if args.output_noise > 0
        else None
    )
    feedbacks = [learned_feedback(entry, load_controller(entry["path"])) for entry in manifest["feedbacks"]]
    started = time.perf_counter()
    results = run_baselines(
        plant,
        ideal["x0"].values,
        ideal["w"].values,
        ideal["u"].values[:, :horizon],
        nominal["u"].values[:, :horizon],
        feedbacks,
        settings,
        horizon=horizon,
        output_noise=noise,
        with_nmpc=not args.no_nmpc,
    ).results
    print(
        f"closed loops in {time.perf_counter() - started:.1f} s, {len(scenarios)} scenarios, noise {args.output_noise}"
    )
    return results, ideal["cost"].values, horizon


def _table(results: dict, j_star: np.ndarray) -> list[dict]:
    """Print one row per controller; return the rows."""
    indices = bootstrap_indices(len(j_star))
    replay = results[REPLAY].cost
    rows = []
    print(
        "| controller | knows | mean J | gap to J* [95 % CI] | J_replay - J [95 % CI] | step time median / p99 / mean |"
    )
    print("|---|---|---|---|---|---|")
    for name, result in results.items():
        gap = gap_to_ideal(result.cost, j_star, indices=indices)
        advantage = replay - result.cost
        low, high = _interval(advantage, indices)
        times = result.step_time()
        rows.append(
            {
                "controller": name,
                "knows": result.knows.label(),
                "mean_J": float(result.cost.mean()),
                "gap": gap.mean,
                "gap_ci": list(gap.ci),
                "replay_minus_J": float(advantage.mean()),
                "replay_minus_J_ci": [low, high],
                "step_seconds": times,
                "scenarios": len(j_star),
            }
        )
        print(
            f"| {name} | {result.knows.label()} | {result.cost.mean():.3f} | {100 * gap.mean:.2f} % "
            f"[{100 * gap.ci[0]:.2f}, {100 * gap.ci[1]:.2f}] | {advantage.mean():.3f} [{low:.3f}, {high:.3f}] | "
            f"{1e6 * times['median_s']:.0f} / {1e6 * times['p99_s']:.0f} / {1e6 * times['mean_s']:.0f} µs |"
        )
    return rows


def _runtime(manifest: dict, results: dict, count: int, horizon: int, ce_name: str) -> dict:
    """The deployable controller stepped through the exported runtime, one scenario at a time,
    and its mean time per step set against the CE output NMPC's of the same run."""
    deployable = next(f for f in manifest["feedbacks"] if f["role"] == "deployable")
    count = min(count, results[deployable["name"]].y.shape[0])
    seconds = runtime_step_seconds(deployable["path"], results[deployable["name"]].y[:count, :horizon])
    print(
        f"OutputFeedback.step of '{deployable['name']}', one scenario at a time ({count} scenarios x {horizon} steps):"
        f" median {1e6 * np.median(seconds):.0f} µs, p99 {1e6 * np.percentile(seconds, 99):.0f} µs,"
        f" mean {1e6 * seconds.mean():.0f} µs"
    )
    runtime = {
        "median_s": float(np.median(seconds)),
        "p99_s": float(np.percentile(seconds, 99)),
        "mean_s": float(seconds.mean()),
    }
    if ce_name in results:
        ce_mean = results[ce_name].step_time()["mean_s"]
        runtime["ce_nmpc_mean_s"] = ce_mean
        print(f"CE output NMPC mean step time / deployable's (same run): {ce_mean / seconds.mean():.0f}x")
    return runtime


def main() -> None:
    args = _arguments()
    out = Path(args.out or tempfile.mkdtemp(prefix="deployable-"))
    out.mkdir(parents=True, exist_ok=True)
    window = (10, 200)  # the paper's (M, m)
    if args.smoke:
        from benchmarks.sweep_cell import make_smoke_stores

        stores = make_smoke_stores(out)
        args.train, args.ideal, args.nominal, args.every, window = (
            stores["train"],
            stores["ideal"],
            stores["nominal"],
            5,
            (2, 6),
        )
    train_url = _truncated_store(args.train, args.n_train, out)
    # The CE NMPC's estimator assumes the noise there is (at least its default 1e-3); the
    # deployable filter's MAP restarts trust exact outputs more (deployable_anchor_sigma).
    settings = NmpcSettings(every=args.every, sigma_y=max(1e-3, args.output_noise))
    design = {"kalman": {"sigma_y": args.kalman_sigma_y, "anchor_sigma_y": deployable_anchor_sigma(args.output_noise)}}
    started = time.perf_counter()
    manifest = fit_feedbacks(
        train_url,
        args.nominal,
        str(out / "controllers"),
        M=window[0],
        m=window[1],
        learner="rf_classifier",
        seed=0,
        design=design,
    )
    print(f"fitted in {time.perf_counter() - started:.1f} s: {[f['name'] for f in manifest['feedbacks']]}")
    results, j_star, horizon = _closed_loops(args, manifest, settings)
    rows = _table(results, j_star)
    runtime = _runtime(manifest, results, args.runtime_scenarios, horizon, settings.nmpc_names()[1])
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "runtime": runtime, "args": vars(args)}, indent=2))


if __name__ == "__main__":
    main()
