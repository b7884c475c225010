"""The deployable output feedback of a run: fitted on the training store, exported, and
scored in closed loop on the validation cloud against the replays (no NMPC: that is the
baselines stage's), with its on-line time per step measured through the exported
runtime, one scenario at a time, as a plant would call it."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from closed_loop.baselines import REPLAY, LearnedFeedback, run_baselines
from closed_loop.metrics import bootstrap_indices, gap_to_ideal
from learning.export import OutputFeedback, export_controller, load_controller
from learning.learners import NATIVE_LEAVES, NATIVE_TREES, PolicyDesign
from learning.native import NativeController, export_native
from learning.native_timing import time_steps_in_c
from learning.sealed_directory import seal_directory
from optimal_control.compiled import compiler
from plants.model import get_model
from storage.store import TrajectoryStore, load_here
from tasks.baselines import usable_scenarios
from tasks.evaluation import fit_policies_on_store

NAME = "deployable"
STEP_REPEATS = 5  # runs of each C step from the same state, the least timed


def runtime_step_seconds(directory: str | Path, y: np.ndarray, runtime=None) -> np.ndarray:
    """Wall seconds of each ``OutputFeedback.step`` of the exported controller in
    ``directory`` (or of ``runtime``'s ``step``) fed the recorded outputs y (B, N, n_y), one
    scenario after the other: (B, N)."""
    runtime = runtime or OutputFeedback(load_controller(directory))
    seconds = np.empty(y.shape[:2])
    for j in range(y.shape[0]):
        runtime.reset()
        for k in range(y.shape[1]):
            started = time.perf_counter()
            runtime.step(y[j, k])
            seconds[j, k] = time.perf_counter() - started
    return seconds


def native_step_seconds(directory: str | Path, y: np.ndarray) -> np.ndarray:
    """The same for the C library under ``directory/native`` (through ctypes)."""
    return runtime_step_seconds(directory, y, runtime=NativeController(directory))


def export_native_beside(controller, directory: Path, horizon: int) -> dict:
    """Issue 25: the C library and the ONNX policy under ``directory/native`` (learning.native),
    with the bounded restart's defaults; what ``native.json`` records, or why it was not
    built.  The caller seals the directory after it (load_controller refuses unlisted files)."""
    if compiler() is None:
        return {"skipped": "no C compiler"}
    if controller.bins is not None:
        return {"skipped": "its inputs snap to the plant's classes, which the C export does not do yet"}
    return export_native(controller, directory, horizon=horizon)


def timed_native(native: dict, directory: Path, y: np.ndarray) -> dict:
    """``native`` with the C library's steps timed on the outputs y (B, N, n_y): through ctypes
    (wall), and in C (``learning.native_timing``: CPU, each step's least of STEP_REPEATS runs
    from the same state, the bound a dedicated target sees).  The library runs the bounded
    restart, not SciPy's, so its own closed loop's outputs would differ; it is timed on the
    Python runtime's outputs, which it steps like any others."""
    if "skipped" in native:
        return native
    seconds = native_step_seconds(directory, y)
    in_c = time_steps_in_c(directory, y, STEP_REPEATS).summary()
    return {**native, "step_seconds": {"mean_s": float(seconds.mean()), "max_s": float(seconds.max()), **in_c}}


def _export(controller, native_controller, directory: Path, train, training: dict, horizon: int) -> dict:
    """The controller, the C library and ONNX policy of ``native_controller`` (the same design
    with the footprint's forest, NATIVE_TREES x NATIVE_LEAVES) into ``directory``, sealed once over all of
    them; what ``native.json`` records."""
    export_controller(
        controller,
        directory,
        output_names=[str(v) for v in train["output"].values],
        dt=float(train["time"].values[1]),
        warmup="none",
        training=training,
        seal=False,
    )
    native = export_native_beside(native_controller, directory, horizon=horizon)
    seal_directory(directory)
    return native


def build_deployable(
    train_url: str,
    ideal_url: str,
    nominal_url: str,
    directory: str | Path,
    *,
    design: PolicyDesign | None = None,
    seed: int = 0,
    runtime_scenarios: int = 5,
) -> dict:
    """Fit the deployable controller on ``train_url``, export it to ``directory`` and
    score it on the validation cloud (ideal and nominal stores): a plain dict for the
    report.  ``design``: :class:`~learning.learners.PolicyDesign`'s defaults if None."""
    horizon = TrajectoryStore(ideal_url).spec.grid.horizon
    design = (design or PolicyDesign()).fitted_to(horizon)
    started = time.perf_counter()
    train = load_here(TrajectoryStore(train_url).dataset())
    footprint = replace(design, trees=NATIVE_TREES, leaves=NATIVE_LEAVES)  # the C library's forest
    (controller, native_controller), samples = fit_policies_on_store(train, [design, footprint], seed)
    fit_seconds = time.perf_counter() - started
    directory = Path(directory)
    training = {"store": train_url, "design": design.describe(), "samples": samples}
    native = _export(controller, native_controller, directory, train, training, horizon=horizon)
    scenarios = usable_scenarios(ideal_url, nominal_url)
    ideal = load_here(TrajectoryStore(ideal_url).dataset()).sel(scenario=scenarios)
    nominal = load_here(TrajectoryStore(nominal_url).dataset()).sel(scenario=scenarios)
    plant = get_model(ideal.attrs["model"])
    runs = run_baselines(
        plant,
        ideal["x0"].values,
        ideal["w"].values,
        ideal["u"].values[:, :horizon],
        nominal["u"].values[:, :horizon],
        [LearnedFeedback(NAME, controller, 0, feature_map=design.feature_map)],
        horizon=horizon,
        with_nmpc=False,
    ).results
    j_star, j_replay, j = ideal["cost"].values, runs[REPLAY].cost, runs[NAME].cost
    indices = bootstrap_indices(len(j_star))
    gap, replay_gap = gap_to_ideal(j, j_star, indices=indices), gap_to_ideal(j_replay, j_star, indices=indices)
    advantage = j_replay - j
    low, high = np.percentile(advantage[indices].mean(axis=1), [2.5, 97.5])
    count = min(runtime_scenarios, len(j))
    seconds = runtime_step_seconds(directory, runs[NAME].y[:count, :horizon])
    return {
        "directory": str(directory),
        "design": design.describe(),
        "samples": samples,
        "fit_seconds": fit_seconds,
        "scenarios": len(j),
        "mean_J": float(j.mean()),
        "gap": gap.mean,
        "gap_ci": list(gap.ci),
        "replay_gap": replay_gap.mean,
        "replay_gap_ci": list(replay_gap.ci),
        "replay_minus_J": float(advantage.mean()),
        "replay_minus_J_ci": [float(low), float(high)],
        "step_seconds": {
            "median_s": float(np.median(seconds)),
            "p99_s": float(np.percentile(seconds, 99)),
            "mean_s": float(seconds.mean()),
            "scenarios": count,
        },
        "native": timed_native(native, directory, runs[NAME].y[:count, :horizon]),
    }


def _anchors(kalman: dict) -> str:
    steps = kalman.get("anchor_steps") or []
    if not steps:
        return ""
    return (
        f"; restarted from the maximum a posteriori estimate of all outputs so far at steps "
        f"{', '.join(map(str, steps))}, weighted by {kalman['anchor_sigma_y']:g}"
    )


def deployable_markdown(summary: dict) -> list[str]:
    """The report's section on the deployable controller."""
    times = summary["step_seconds"]
    low, high = summary["replay_minus_J_ci"]
    verdict = "beats" if low > 0 else ("loses to" if high < 0 else "does not beat, at 95 %,")
    kalman = summary["design"]["kalman"]
    return [
        "## The deployable output feedback",
        "",
        "A forest policy of (x, w, k), fitted on the stored optimal trajectories (where u*_k is exactly a function",
        f"of them; {summary['samples']} samples), run on line on an {kalman['kind'].upper()}'s estimate of (x, w) from",
        f"the outputs (assumed output noise {kalman['sigma_y']:g}{_anchors(kalman)}): it needs only the outputs.",
        "Exported to",
        f"`{Path(summary['directory']).name}/` beside the paper's controllers (`learning.export.load_controller`,",
        "`OutputFeedback(controller).step(y_k) -> u_k`).",
        "",
        "| controller | mean J | gap to J* [95 % CI] | mean J_replay - mean J [95 % CI] |",
        "|---|---|---|---|",
        f"| deployable output feedback | {summary['mean_J']:.3f} | {100 * summary['gap']:.2f} % "
        f"[{100 * summary['gap_ci'][0]:.2f}, {100 * summary['gap_ci'][1]:.2f}] | {summary['replay_minus_J']:.3f} "
        f"[{low:.3f}, {high:.3f}] |",
        f"| nominal open-loop replay | | {100 * summary['replay_gap']:.2f} % "
        f"[{100 * summary['replay_gap_ci'][0]:.2f}, {100 * summary['replay_gap_ci'][1]:.2f}] | 0 |",
        "",
        f"On {summary['scenarios']} validation scenarios it {verdict} the nominal replay.  On-line time per step",
        f"through `OutputFeedback.step`, one scenario at a time ({times['scenarios']} scenarios): median "
        f"{1e6 * times['median_s']:.0f} µs, p99 {1e6 * times['p99_s']:.0f} µs, mean {1e6 * times['mean_s']:.0f} µs.",
        "`--baselines` sets it beside both NMPCs.",
        "",
        *_native_markdown(summary.get("native") or {"skipped": "not built"}),
    ]


def _forest_text(forest: dict | None) -> str:
    if not forest:  # a summary written before the C library had a forest of its own
        return "the Python runtime's"
    return f"{forest['trees']} trees of {forest['leaves']} leaves in all, chosen for footprint"


def _steps_text(steps: list[int]) -> str:
    return ", ".join(map(str, steps)) if steps else "none"


def _native_markdown(native: dict) -> list[str]:
    if "skipped" in native:
        return [f"The C library was not built: {native['skipped']}.", ""]
    times, restart = native["step_seconds"], native["restart"]
    counts = restart["evaluations"]
    evaluations = " then ".join(map(str, counts)) if isinstance(counts, list) else str(counts)
    return [
        f"The controller as one C library (`native/`, no Python at run time; its MAP restarts by "
        f"Levenberg-Marquardt, {evaluations} residual evaluations spread over steps, at most "
        f"{restart['budget']} rollout chunks of {restart['chunk']} steps per step, at the restart steps "
        f"{_steps_text(native['kalman']['anchor_steps'])} the budget ends in time):",
        f"its forest {_forest_text(native.get('forest'))}; {native['library_bytes']} bytes; per step through "
        f"ctypes, mean {1e6 * times['mean_s']:.1f} µs, "
        f"worst {1e6 * times['max_s']:.0f} µs{_in_c_text(times)}. The policy is also `native/policy.onnx`.",
        "",
    ]


def _in_c_text(times: dict) -> str:
    if "least_cpu_max_s" not in times:  # a summary written before the steps were timed in C
        return ""
    median, worst = times["least_cpu_median_s"], times["least_cpu_max_s"]
    return (
        f"; in C, each step's least CPU time of {times['repeats']} runs from the same state: median "
        f"{1e6 * median:.1f} µs, worst {1e6 * worst:.0f} µs ({worst / median:.1f}x the median; the first "
        f"runs' worst {1e6 * times['cpu_max_s']:.0f} µs, interrupts included)"
    )
