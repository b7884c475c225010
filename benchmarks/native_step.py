"""The deployable controller without Python: footprint, time per step and gap to J* of its C
library (``learning.native``) beside the Python runtimes, for each policy family given.

For each forest (trees x leaves), fitted on the training store as the deployable is, on the
validation cloud (ideal and nominal stores): the C library's size, its mean and worst step timed
inside C (a C program replays each closed loop's outputs, clock_gettime around mpc_step) and
through ctypes, and its gap to J*, from closed loops stepped through the library; beside it, on
the first family, today's Python runtime (``OutputFeedback``: the EKF restarted by SciPy's
trust-region MAP) and the Python runtime of the bounded restart (the C library's own arithmetic:
their inputs are compared), and the same filter with the ONNX policy (onnxruntime).

    python benchmarks/native_step.py --train T --ideal I --nominal N [--families 50x5000,10x500]
        [--evaluations 8,15,30/10] [--budgets 12,6] [--scenarios 40] [--python-scenarios 5] [--scipy-gap]
        [--anchors 20/40/80/160,15/30/60/160] [--anchor-sigmas 1e-3,3e-4] [--repeats 5]

An evaluation count written a/b/... is one per restart, in the anchors' order, the last repeated.
Without ``--anchors`` each schedule keeps the deployable's restarts it ends in time, as the
export does (``fitted_schedule``); with it, a schedule that ``check_schedule`` refuses (a restart
that cannot end before the next anchor) is printed as such.  The forest is fitted once per family:
the policy does not depend on the filter, whose restarts and MAP σ each row may change.
Each configuration also prints one markdown row: family, bytes, evaluations, budget, the steps
the restarts land at, gap, CPU mean / median / p99.9 / worst per step in C, worst / median, and
the slowest step's median over the loops / median (the schedule's worst without one-off noise), and
the median / worst of each step's least CPU time over ``--repeats`` runs from the same state, with
their ratio (the step's own work: on a shared machine one interrupt is 10x a 2 µs step).
    python benchmarks/native_step.py --smoke   # no store: a small synthetic policy, 3 loops of 40 steps
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from closed_loop.bounded_restart import BoundedRestart, check_schedule, fitted_schedule
from closed_loop.controllers import OpenLoopReplay, PolicyFeedback, simulate_controllers
from closed_loop.metrics import bootstrap_indices, gap_to_ideal
from learning.export import OutputFeedback
from learning.learners import DEPLOYABLE_KALMAN, PolicyDesign
from learning.native import (
    NATIVE_DIRECTORY,
    NativeController,
    PythonRuntime,
    SteppedController,
    export_native,
    load_onnx_policy,
)
from learning.native_timing import time_steps_in_c
from plants.model import get_model


def timed_steps(runtime, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each ``runtime.step``'s wall and thread CPU seconds (B, N) on the outputs y (B, N, n_y), and its inputs."""
    seconds, cpu, inputs = np.empty(y.shape[:2]), np.empty(y.shape[:2]), []
    for j in range(y.shape[0]):
        runtime.reset()
        for k in range(y.shape[1]):
            started, started_cpu = time.perf_counter(), time.thread_time()
            inputs.append(runtime.step(y[j, k]))
            cpu[j, k] = time.thread_time() - started_cpu
            seconds[j, k] = time.perf_counter() - started
    return seconds, cpu, np.asarray(inputs).reshape(*y.shape[:2], -1)


def closed_loops(model, controllers, cloud) -> dict:
    return simulate_controllers(model, controllers, cloud["x0"], cloud["w"], horizon=cloud["horizon"])


def gap_text(j: np.ndarray, j_star: np.ndarray) -> str:
    gap = gap_to_ideal(j, j_star, indices=bootstrap_indices(j_star.size))
    return f"{100 * gap.mean:.2f} % [{100 * gap.ci[0]:.2f}, {100 * gap.ci[1]:.2f}]"


def time_text(seconds: np.ndarray) -> str:
    return (
        f"mean {1e6 * seconds.mean():.1f} µs, median {1e6 * np.median(seconds):.1f} µs, "
        f"worst {1e6 * seconds.max():.0f} µs ({seconds.size} steps)"
    )


def native_row(controller, cloud, restart: BoundedRestart, scratch: Path, label: str, repeats: int = 1) -> dict:
    """Export, closed loops through the library, its times in C and through ctypes."""
    directory = scratch / f"{label} {restart.evaluations} {restart.budget}"  # a fresh directory per library
    description = export_native(controller, directory, restart, horizon=cloud["horizon"])
    batch = cloud["x0"].shape[0]
    runs = closed_loops(
        cloud["model"], [SteppedController("c", [NativeController(directory) for _ in range(batch)])], cloud
    )
    y = runs["c"].y[:, : cloud["horizon"]]
    times = time_steps_in_c(directory, y, repeats)
    through_ctypes, _, _ = timed_steps(NativeController(directory), y)
    assert np.array_equal(times.u, runs["c"].u), "the C replay must give the closed loop's inputs"
    return {
        "label": label,
        "bytes": description["library_bytes"],
        "policy_source_bytes": (directory / NATIVE_DIRECTORY / "policy.c").stat().st_size,
        "gap": gap_text(runs["c"].cost, cloud["j_star"]),
        "in_c": times.wall,
        "cpu_in_c": times.cpu,
        "least_cpu": times.least_cpu,
        "ctypes": through_ctypes,
        "u": runs["c"].u,
        "directory": directory,
    }


def python_rows(controller, cloud, restart: BoundedRestart, native: dict, count: int) -> list[str]:
    """Today's runtime and the bounded restart's in Python, and the ONNX policy, beside the C library."""
    model, batch, lines = cloud["model"], cloud["x0"].shape[0], []
    onnx = load_onnx_policy(native["directory"], controller)
    runs = closed_loops(
        model,
        [
            PolicyFeedback("trf", controller, controller.feature_map),
            SteppedController(
                "bounded", [PythonRuntime(controller, restart, horizon=cloud["horizon"]) for _ in range(batch)]
            ),
            SteppedController(
                "onnx",
                [PythonRuntime(controller, restart, horizon=cloud["horizon"], policy=onnx) for _ in range(batch)],
            ),
        ]
        + ([OpenLoopReplay("replay", cloud["replay"])] if cloud["replay"] is not None else []),
        cloud,
    )
    y = runs["trf"].y[:count, : cloud["horizon"]]
    trf_seconds, trf_cpu, _ = timed_steps(OutputFeedback(controller), y)
    bounded_seconds, bounded_cpu, _ = timed_steps(PythonRuntime(controller, restart, horizon=cloud["horizon"]), y)
    difference = np.abs(runs["bounded"].u - native["u"]).max()
    onnx_difference = np.abs(runs["onnx"].u - runs["bounded"].u).max()
    lines.append(
        f"  Python, today's (SciPy trust-region MAP): gap {gap_text(runs['trf'].cost, cloud['j_star'])}; "
        f"OutputFeedback.step {time_text(trf_seconds)}; CPU {time_text(trf_cpu)}, worst / median "
        f"{trf_cpu.max() / np.median(trf_cpu):.1f}"
    )
    lines.append(
        f"  Python, bounded restart: gap {gap_text(runs['bounded'].cost, cloud['j_star'])}; "
        f"step {time_text(bounded_seconds)}; CPU {time_text(bounded_cpu)}, worst / median "
        f"{bounded_cpu.max() / np.median(bounded_cpu):.1f}; max |u_C - u_Python| = {difference:.3g}"
    )
    lines.append(
        f"  ONNX policy on the bounded filter: gap {gap_text(runs['onnx'].cost, cloud['j_star'])}; "
        f"max |u_ONNX - u_Python| = {onnx_difference:.3g}"
    )
    if "replay" in runs:
        lines.append(f"  nominal open-loop replay: gap {gap_text(runs['replay'].cost, cloud['j_star'])}")
    return lines


def store_cloud(ideal_url: str, nominal_url: str, limit: int | None) -> dict:
    from storage.store import TrajectoryStore, load_here
    from tasks.baselines import usable_scenarios

    scenarios = usable_scenarios(ideal_url, nominal_url)[:limit]
    ideal = load_here(TrajectoryStore(ideal_url).dataset()).sel(scenario=scenarios)
    nominal = load_here(TrajectoryStore(nominal_url).dataset()).sel(scenario=scenarios)
    horizon = ideal.sizes["time"] - 1
    return {
        "model": get_model(ideal.attrs["model"]),
        "x0": ideal["x0"].values,
        "w": ideal["w"].values,
        "j_star": ideal["cost"].values,
        "replay": nominal["u"].values[:, :horizon],
        "horizon": horizon,
    }


def smoke_cloud() -> tuple[dict, object]:
    """3 reactor loops of 40 steps and the tests' synthetic policy; 'J*' is a constant input's cost."""
    from plants.sampling import draw_scenarios
    from tests.learning.policies import HORIZON, synthetic_policy

    model = get_model("parallel_reactor")
    draws = draw_scenarios(model, 11, range(3))
    middle = 0.5 * (np.asarray(model.input_lower) + np.asarray(model.input_upper))
    replay = np.broadcast_to(middle, (3, HORIZON, model.n_u)).copy()
    cloud = {"model": model, "x0": draws.x0, "w": draws.w, "replay": None, "horizon": HORIZON}
    constant = simulate_controllers(model, [OpenLoopReplay("constant", replay)], draws.x0, draws.w, horizon=HORIZON)
    cloud["j_star"] = constant["constant"].cost
    return cloud, synthetic_policy(model)


def fitted(train_url: str, trees: int, leaves: int, horizon: int):
    """The deployable design's forest on the training store (its policy does not depend on the filter)."""
    from storage.store import TrajectoryStore, load_here
    from tasks.evaluation import fit_policy_on_store

    train = load_here(TrajectoryStore(train_url).dataset())
    design = PolicyDesign(kalman=DEPLOYABLE_KALMAN, trees=trees, leaves=leaves).fitted_to(horizon)
    controller, _ = fit_policy_on_store(train, design, 0)
    return controller


def with_filter(controller, horizon: int, anchors: tuple[int, ...] | None, sigma: float | None):
    """``controller`` read through the deployable filter with other MAP restarts or another MAP σ."""
    kalman = controller.feature_map.kalman
    if anchors is not None:
        kalman = replace(kalman, anchor_steps=tuple(a for a in anchors if a < horizon))
    if sigma is not None:
        kalman = replace(kalman, anchor_sigma_y=sigma)
    return controller.with_filter(kalman)


def scipy_gap(controller, cloud) -> str:
    """The Python runtime's gap (OutputFeedback's filter: the EKF restarted by SciPy's MAP)."""
    runs = closed_loops(cloud["model"], [PolicyFeedback("trf", controller, controller.feature_map)], cloud)
    return gap_text(runs["trf"].cost, cloud["j_star"])


def plan_text(restart: BoundedRestart) -> str:
    counts = restart.evaluations
    return str(counts) if isinstance(counts, int) else "/".join(map(str, counts))


def markdown_row(controller, row: dict, restart: BoundedRestart, label: str) -> str:
    kalman, cpu, least = controller.feature_map.kalman, row["cpu_in_c"], row["least_cpu"]
    lands = [restart.restart_step(a, order) for order, a in enumerate(kalman.anchor_steps)]
    median, typical = np.median(cpu), np.median(cpu, axis=0).max()  # the slowest step k's median over loops
    return (
        f"| {label} | {row['bytes']} | {plan_text(restart)} | {restart.budget} | {', '.join(map(str, lands))} | "
        f"{row['gap']} | {1e6 * cpu.mean():.1f} / {1e6 * median:.1f} / {1e6 * np.quantile(cpu, 0.999):.0f} / "
        f"{1e6 * cpu.max():.0f} µs | {cpu.max() / median:.1f} | {typical / median:.1f} | "
        f"{1e6 * np.median(least):.1f} / {1e6 * least.max():.0f} µs, {least.max() / np.median(least):.1f} |"
    )


def as_exported(controller, restart: BoundedRestart, horizon: int):
    """``controller`` with the restarts the export keeps at ``restart``'s schedule."""
    return controller.with_filter(fitted_schedule(controller.feature_map.kalman, restart, horizon))


def report(
    controller, cloud, restart: BoundedRestart, scratch: Path, label: str, python_count: int, repeats: int = 1
) -> None:
    try:
        check_schedule(controller.feature_map.kalman, restart, cloud["horizon"])
    except ValueError as refused:
        print(f"| {label} | | {plan_text(restart)} | {restart.budget} | refused: {refused} |", flush=True)
        return
    row = native_row(controller, cloud, restart, scratch, label, repeats)
    print(
        f"{label}, {restart.evaluations} evaluations per restart, budget {restart.budget} chunks of "
        f"{restart.chunk} steps: C library {row['bytes']} bytes "
        f"(policy.c {row['policy_source_bytes']} bytes of source); gap {row['gap']}; "
        f"step in C {time_text(row['in_c'])}, CPU {time_text(row['cpu_in_c'])}; "
        f"through ctypes {time_text(row['ctypes'])}",
        flush=True,
    )
    print(markdown_row(controller, row, restart, label), flush=True)
    if python_count:
        for line in python_rows(controller, cloud, restart, row, python_count):
            print(line, flush=True)


def arguments() -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train")
    parser.add_argument("--ideal")
    parser.add_argument("--nominal")
    parser.add_argument("--families", default="50x5000", help="forests trees x leaves, comma-separated")
    parser.add_argument("--evaluations", default="12/8", help="residual evaluations per restart, comma-separated")
    parser.add_argument(
        "--budgets", default=str(BoundedRestart().budget), help="rollout chunks per control step, comma-separated"
    )
    parser.add_argument("--scenarios", type=int, default=None, help="the first usable validation scenarios only")
    parser.add_argument("--python-scenarios", type=int, default=5, help="timed through the Python runtimes (0: none)")
    parser.add_argument("--scipy-gap", action="store_true", help="the SciPy-MAP Python runtime's gap, per family")
    parser.add_argument("--scipy-only", action="store_true", help="with --scipy-gap: no C library rows")
    parser.add_argument(
        "--anchors",
        help="the MAP restarts' steps a/b/..., sets comma-separated (default: the deployable's kept in time)",
    )
    parser.add_argument(
        "--anchor-sigmas", help="the MAP restarts' trust in the outputs, comma-separated (default: the design's)"
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=5,
        help="runs of each step from the same state in the C timer; the least is the step's own work (1: none)",
    )
    parser.add_argument("--smoke", action="store_true")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats: must be an integer >= 1, got {args.repeats}")
    return parser, args


def grid(args: argparse.Namespace, cloud: dict, scratch: Path) -> None:
    """Every family x filter (anchors, MAP σ) x evaluations x budget of the arguments, one row each."""
    evaluations = [tuple(int(v) for v in e.split("/")) for e in args.evaluations.split(",")]
    budgets = [int(b) for b in args.budgets.split(",")]
    filters = [
        (None if a is None else tuple(int(v) for v in a.split("/")), sigma)
        for a in (args.anchors.split(",") if args.anchors else [None])
        for sigma in ([float(v) for v in args.anchor_sigmas.split(",")] if args.anchor_sigmas else [None])
    ]
    for index, family in enumerate(args.families.split(",")):
        trees, leaves = (int(v) for v in family.split("x"))
        forest = fitted(args.train, trees, leaves, cloud["horizon"])
        for anchors, sigma in filters:
            controller = with_filter(forest, cloud["horizon"], anchors, sigma)
            label = f"forest {family}" + (
                "" if anchors is None and sigma is None else f", MAP σ {controller.feature_map.kalman.anchor_sigma_y:g}"
            )
            if args.scipy_gap:
                print(f"{label}: Python runtime (SciPy MAP) gap {scipy_gap(controller, cloud)}", flush=True)
            if args.scipy_only:
                continue
            for count in evaluations:
                for budget in budgets:
                    first = index == 0 and count == evaluations[0] and budget == budgets[0]
                    restart = BoundedRestart(evaluations=count, budget=budget)
                    report(
                        controller if anchors is not None else as_exported(controller, restart, cloud["horizon"]),
                        cloud,
                        restart,
                        scratch,
                        label,
                        args.python_scenarios if first and (anchors, sigma) == filters[0] else 0,
                        args.repeats,
                    )


def main() -> None:
    parser, args = arguments()
    with tempfile.TemporaryDirectory() as scratch:
        if args.smoke:
            cloud, controller = smoke_cloud()
            report(controller, cloud, BoundedRestart(evaluations=6), Path(scratch), "smoke 5x300", 1, args.repeats)
            return
        if not (args.train and args.ideal and args.nominal):
            parser.error("--train, --ideal and --nominal: all three stores are needed (or --smoke)")
        grid(args, store_cloud(args.ideal, args.nominal, args.scenarios), Path(scratch))


if __name__ == "__main__":
    main()
