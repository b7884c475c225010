"""One sweep cell: today's code path against the one before the speed-up, interleaved.

    .venv/bin/python benchmarks/sweep_cell.py --train /tmp/paper_stores/train.zarr \\
        --ideal /tmp/paper_stores/ideal.zarr --nominal /tmp/paper_stores/nominal.zarr \\
        --M 10 --m 200 --n-q 500 --seed 0 --repeats 2
    .venv/bin/python benchmarks/sweep_cell.py --smoke      # tiny van der Pol stores, made here

The baseline is a faithful copy of the cell as it was (``_baseline_*`` below: four
forest fits with ``n_jobs=1`` -- 33 % split by sample, 33 % split by scenario, the
refit on everything, the nominal controller --, each score predicted twice, sklearn's
``predict`` once per closed-loop step and controller, the two closed loops one after
the other); the candidate is ``tasks.evaluation.evaluate_cell`` as the sweep runs it
(two forest fits on every core, scores of the controller itself: out of bag by
sample, on the ideal validation campaign's samples by scenario).  Both run on the same
loaded stores, alternated, ``--repeats`` times each.  The closed-loop costs of every
validation scenario and every metric made from them must agree bit for bit (checked);
the accuracies, whose held-out sets differ by design, are printed side by side.  With
``--check-splits`` (always in ``--smoke``) the candidate also runs once, untimed, with
``scores="splits"``, and its whole record (accuracies and confusion matrices of both
33 % splits included) must equal the baseline's.  The last line is the ratio of the
median wall times.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
from sklearn.metrics import accuracy_score, confusion_matrix
from sklearn.model_selection import GroupShuffleSplit, train_test_split

from closed_loop.metrics import closed_loop_metrics
from closed_loop.windows import latest_window
from learning.learners import learner_spec
from plants.discretization import batch_plant
from plants.model import get_model
from storage import schema
from storage.store import TrajectoryStore
from storage.training import derive_training_set
from tasks.evaluation import evaluate_cell

# --- the cell as it was (commit 3c40100), kept verbatim in what it computes ----------


def _baseline_fit(features, targets, groups, *, learner, bins, seed, evaluate_splits, test_size=0.33):
    factory = learner_spec(learner).factory
    x = np.asarray(features, dtype=float)
    y = np.asarray(targets)
    scores = {}
    if evaluate_splits:
        by_sample = train_test_split(np.arange(len(y)), test_size=test_size, random_state=seed)
        splitter = GroupShuffleSplit(n_splits=1, test_size=test_size, random_state=seed)
        by_scenario = next(splitter.split(x, y, groups))
        for name, (train, test) in (("by_sample", by_sample), ("by_scenario", by_scenario)):
            estimator = factory(seed).fit(x[train], y[train])
            x_train, y_train, x_test, y_test = x[train], y[train], x[test], y[test]
            scores[name] = {
                "train": float(accuracy_score(y_train, estimator.predict(x_train))),
                "test": float(accuracy_score(y_test, estimator.predict(x_test))),
                "train_confusion": confusion_matrix(y_train, estimator.predict(x_train), labels=bins.classes).tolist(),
                "test_confusion": confusion_matrix(y_test, estimator.predict(x_test), labels=bins.classes).tolist(),
            }
    return factory(seed).fit(x, y), scores


def _baseline_fit_on_store(ds, M, m, learner, seed, *, n_q=None, evaluate_splits=True):
    plant = get_model(ds.attrs["model"])
    bins = plant.input_bins
    spec = learner_spec(learner)
    scenarios = None
    if n_q is not None:
        solved = ds["scenario"].values[schema.solved_mask(ds["status"].values)]
        scenarios = solved[:n_q]
    train = derive_training_set(ds, M, m, targets=spec.target_kind, bins=bins, scenarios=scenarios)
    estimator, scores = _baseline_fit(
        train.features,
        train.targets,
        train.scenario,
        learner=learner,
        bins=bins,
        seed=seed,
        evaluate_splits=evaluate_splits,
    )

    def controller(windows):
        u = bins.input_of(estimator.predict(np.asarray(windows, dtype=float)))[:, None]
        return np.clip(u, plant.input_lower, plant.input_upper)

    return controller, scores, len(train)


def _baseline_closed_loop(model, feedback, x0, w, *, M, horizon, dt, substeps, warmup):
    plant = batch_plant(model, float(dt), int(substeps))
    batch = x0.shape[0]
    lower = np.asarray(model.input_lower, dtype=float)
    upper = np.asarray(model.input_upper, dtype=float)
    x = np.empty((batch, horizon + 1, model.n_x))
    u = np.empty((batch, horizon, model.n_u))
    y = np.empty((batch, horizon + 1, model.n_y))
    cost = np.zeros(batch)
    x[:, 0] = x0
    previous_u = np.broadcast_to(0.5 * (lower + upper), (batch, model.n_u))
    for k in range(horizon):
        y[:, k] = plant.measure(x[:, k], previous_u, w)
        if k < M and warmup.policy == "constant":
            u_k = np.broadcast_to(np.asarray(warmup.value, dtype=float), (batch, model.n_u))
        else:
            if k >= M:
                history = y[:, k - M : k + 1]
            else:
                history = np.concatenate([np.repeat(y[:, :1], M - k, axis=1), y[:, : k + 1]], axis=1)
            u_k = np.asarray(feedback(latest_window(history, M)), dtype=float).reshape(batch, model.n_u)
        u[:, k] = np.clip(u_k, lower, upper)
        x[:, k + 1] = plant.step(x[:, k], u[:, k], w)
        cost += plant.stage_cost(x[:, k + 1], u[:, k], w)
        previous_u = u[:, k]
    return cost


def baseline_cell(train_ds, ideal_ds, nominal_ds, *, M, m, learner, seed, n_q, warmup):
    plant = get_model(ideal_ds.attrs["model"])
    learned, scores, n_samples = _baseline_fit_on_store(train_ds, M, m, learner, seed, n_q=n_q)
    nominal, _, _ = _baseline_fit_on_store(nominal_ds, M, m, learner, seed, evaluate_splits=False)
    solved = schema.solved_mask(ideal_ds["status"].values)
    ideal = ideal_ds.isel(scenario=np.flatnonzero(solved))
    x0, w = ideal["x0"].values, ideal["w"].values
    horizon = ideal.sizes["time"] - 1
    dt = float(ideal["time"].values[1] - ideal["time"].values[0])
    substeps = int(json.loads(ideal.attrs["campaign_config"])["substeps"])

    def run(controller):
        return _baseline_closed_loop(
            plant, controller, x0, w, M=M, horizon=horizon, dt=dt, substeps=substeps, warmup=warmup
        )

    j_ideal = ideal["cost"].values
    j_nominal, j_learned = run(nominal), run(learned)
    metrics = closed_loop_metrics(j_ideal, j_nominal, j_learned, seed=seed).as_dict()
    return {
        "metrics": metrics,
        "scores": scores,
        "n_samples": n_samples,
        "J_nominal": j_nominal.tolist(),
        "J_learned": j_learned.tolist(),
    }


# --- the candidate: today's cell -----------------------------------------------------


def candidate_cell(train_ds, ideal_ds, nominal_ds, *, M, m, learner, seed, n_q, warmup, scores="held_out"):
    result = evaluate_cell(
        train_ds, ideal_ds, nominal_ds, M=M, m=m, learner=learner, seed=seed, n_q=n_q, warmup=warmup, scores=scores
    )
    scores = {
        s.split: {
            "train": s.train_score,
            "test": s.test_score,
            "train_confusion": s.train_confusion.tolist(),
            "test_confusion": s.test_confusion.tolist(),
        }
        for s in result.learned.scores
    }
    return {
        "metrics": result.metrics.as_dict(),
        "scores": scores,
        "n_samples": result.n_samples,
        "J_nominal": result.j_nominal.tolist(),
        "J_learned": result.j_learned.tolist(),
    }


# --- stores and driver ---------------------------------------------------------------


def make_smoke_stores(root: Path) -> dict[str, str]:
    """Tiny van der Pol campaigns (horizon 20) solved in this process."""
    from optimal_control.campaign import CampaignSpec
    from tasks.solving import solve_chunk

    urls = {}
    for name, n, seed, nominal in (("train", 12, 1, False), ("ideal", 6, 101, False), ("nominal", 6, 101, True)):
        spec = CampaignSpec(model="van_der_pol", horizon=20, n_scenarios=n, seed=seed, nominal_w=nominal)
        store = TrajectoryStore.create(str(root / f"{name}.zarr"), spec, chunk_size=6)
        for chunk in store.pending_chunks():
            solve_chunk(store.url, chunk)
        urls[name] = store.url
    return urls


def _summary(record: dict) -> str:
    metrics = record["metrics"]
    keys = (
        "recovered_advantage",
        "recovered_advantage_ci",
        "recovered_ratio_of_means",
        "recovered_median_per_scenario",
        "gain_ideal",
        "gain_learned",
        "learned_beats_ideal",
    )
    text = ", ".join(f"{key} {metrics[key]}" for key in keys)
    return (
        f"{text}; n_samples {record['n_samples']}; "
        f"mean J_nominal {np.mean(record['J_nominal']):.9f}, mean J_learned {np.mean(record['J_learned']):.9f}"
    )


def _accuracies(record: dict) -> str:
    return ", ".join(
        f"{split} test {s['test']:.4f} train {s['train']:.4f}" for split, s in sorted(record["scores"].items())
    )


def _closed_loop_part(record: dict) -> str:
    return json.dumps({key: record[key] for key in ("metrics", "n_samples", "J_nominal", "J_learned")}, sort_keys=True)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train")
    parser.add_argument("--ideal")
    parser.add_argument("--nominal")
    parser.add_argument("--M", type=int, default=10)
    parser.add_argument("--m", type=int, default=200)
    parser.add_argument("--n-q", type=int, default=None, help="Training scenarios (default: all solved).")
    parser.add_argument("--learner", default="rf_classifier")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--warmup", choices=("pad", "upper", "lower"), default="pad")
    parser.add_argument("--repeats", type=int, default=2, help="Runs of each path, alternated.")
    parser.add_argument("--smoke", action="store_true", help="Tiny van der Pol stores made here (M 2, m 6).")
    parser.add_argument(
        "--check-splits",
        action="store_true",
        help="Also run the candidate with the paper's 33 %% splits; its record must equal the baseline's.",
    )
    return parser


def _stores(parser: argparse.ArgumentParser, args: argparse.Namespace, root: Path) -> dict[str, str]:
    """The three stores of the cell: made under ``root`` with --smoke (which also sets its
    sizes), else the ones given."""
    if args.smoke:
        args.M, args.m, args.repeats, args.check_splits = 2, 6, 1, True
        return make_smoke_stores(root)
    if not (args.train and args.ideal and args.nominal):
        parser.error("--train, --ideal and --nominal are needed unless --smoke")
    return {"train": args.train, "ideal": args.ideal, "nominal": args.nominal}


def _cell(parser: argparse.ArgumentParser, args: argparse.Namespace, model: str) -> dict:
    from tasks.sweeping import warmup_policy

    if args.warmup != "pad" and args.learner.endswith("past_inputs"):
        parser.error("--warmup: the baseline copy covers pad / upper / lower for the plain learners")
    cell = dict(
        M=args.M, m=args.m, learner=args.learner, seed=args.seed, n_q=args.n_q, warmup=warmup_policy(args.warmup, model)
    )
    if cell["warmup"].policy not in ("pad", "constant"):
        raise SystemExit("warmup: the baseline copy covers pad and constant")
    return cell


def _timed_runs(data: dict, cell: dict, repeats: int) -> tuple[dict, dict[str, list[float]], dict[str, list[float]]]:
    """Baseline and candidate alternated ``repeats`` times: the last record of each, and
    their wall and CPU seconds per run."""
    times: dict[str, list[float]] = {"baseline": [], "candidate": []}
    cpu: dict[str, list[float]] = {"baseline": [], "candidate": []}
    records = {}
    for repeat in range(repeats):
        for name, run in (("baseline", baseline_cell), ("candidate", candidate_cell)):
            started, started_cpu = time.perf_counter(), time.process_time()
            records[name] = run(data["train"], data["ideal"], data["nominal"], **cell)
            times[name].append(time.perf_counter() - started)
            cpu[name].append(time.process_time() - started_cpu)
            print(
                f"run {repeat + 1} {name}: {times[name][-1]:.2f} s wall, {cpu[name][-1]:.2f} s CPU "
                f"(all threads; load {os.getloadavg()[0]:.2f})",
                flush=True,
            )
    return records, times, cpu


def _check_records(records: dict) -> None:
    for name in ("baseline", "candidate"):
        print(f"{name} metrics: {_summary(records[name])}")
    for name, estimate in (("baseline", "33 % splits"), ("candidate", "out of bag / validation campaign")):
        print(f"{name} accuracies ({estimate}): {_accuracies(records[name])}")
    same = _closed_loop_part(records["baseline"]) == _closed_loop_part(records["candidate"])
    print(f"closed-loop costs and all metrics identical: {same}")
    if not same:
        raise SystemExit("the candidate's closed loop differs from the baseline's")


def _check_splits(data: dict, cell: dict, baseline_record: dict) -> None:
    started = time.perf_counter()
    splits = candidate_cell(data["train"], data["ideal"], data["nominal"], **cell, scores="splits")
    identical = json.dumps(splits, sort_keys=True) == json.dumps(baseline_record, sort_keys=True)
    print(
        f"candidate with scores='splits' ({time.perf_counter() - started:.2f} s, untimed): whole record "
        f"(33 % split accuracies and confusions included) identical to the baseline's: {identical}"
    )
    if not identical:
        raise SystemExit("scores='splits' does not reproduce the baseline's record")


def main() -> None:
    parser = _parser()
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as root:
        stores = _stores(parser, args, Path(root))
        data = {name: TrajectoryStore(url).dataset().load() for name, url in stores.items()}
        cell = _cell(parser, args, data["ideal"].attrs["model"])
        print(
            f"cell M {args.M}, m {args.m}, n_q {args.n_q or 'all'}, {args.learner}, seed {args.seed}; "
            f"stores {stores}; {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}",
            flush=True,
        )
        records, times, cpu = _timed_runs(data, cell, args.repeats)
        _check_records(records)
        if args.check_splits:
            _check_splits(data, cell, records["baseline"])
    baseline, candidate = statistics.median(times["baseline"]), statistics.median(times["candidate"])
    cpu_baseline, cpu_candidate = statistics.median(cpu["baseline"]), statistics.median(cpu["candidate"])
    print(
        f"median CPU: baseline {cpu_baseline:.2f} s, candidate {cpu_candidate:.2f} s "
        f"(ratio {cpu_baseline / cpu_candidate:.2f}x: what is left when no core is free)"
    )
    print(f"median wall: baseline {baseline:.2f} s, candidate {candidate:.2f} s")
    print(f"speed ratio (baseline / candidate): {baseline / candidate:.2f}x")


if __name__ == "__main__":
    main()
