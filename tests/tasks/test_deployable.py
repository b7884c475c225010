"""tasks/deployable.py on the small plant's campaigns: the exported controller is the one
scored, and the summary's numbers agree with each other and with the report's words."""

from dataclasses import replace

import numpy as np
import pytest

from learning.export import OutputFeedback, load_controller
from learning.learners import DEPLOYABLE_KALMAN, PolicyDesign
from plants.model import get_model
from tasks.baselines import usable_scenarios
from tasks.deployable import build_deployable, deployable_markdown, runtime_step_seconds


@pytest.fixture(scope="module")
def deployable(validation_stores, tmp_path_factory):
    directory = tmp_path_factory.mktemp("deployable") / "deployable"
    stores = validation_stores
    # A MAP restart at step 5, which the C library's default budget ends within the 20 steps
    # (the design's own, from step 15 on, do not fit): the restarts run in every runtime.
    design = PolicyDesign(trees=5, leaves=50, kalman=replace(DEPLOYABLE_KALMAN, anchor_steps=(5,)))
    summary = build_deployable(stores["train"], stores["ideal"], stores["nominal"], directory, design=design)
    return summary, directory, stores


def test_the_summary_scores_every_usable_validation_scenario(deployable):
    summary, directory, stores = deployable
    assert summary["scenarios"] == len(usable_scenarios(stores["ideal"], stores["nominal"])) > 0
    assert summary["directory"] == str(directory)
    assert summary["design"]["trees"] == 5 and summary["samples"] > 0
    for mean, (low, high) in (
        (summary["gap"], summary["gap_ci"]),
        (summary["replay_gap"], summary["replay_gap_ci"]),
        (summary["replay_minus_J"], summary["replay_minus_J_ci"]),
    ):
        assert low <= mean <= high
    assert summary["step_seconds"]["scenarios"] == min(5, summary["scenarios"])


def test_the_exported_controller_steps_within_the_input_bounds(deployable):
    _summary, directory, _stores = deployable
    plant = get_model("van_der_pol")
    runtime = OutputFeedback(load_controller(directory))
    runtime.reset()
    inputs = np.array([runtime.step(np.zeros(plant.n_y)) for _ in range(4)])
    lower, upper = np.asarray(plant.input_lower), np.asarray(plant.input_upper)
    assert np.all(inputs >= lower - 1e-12) and np.all(inputs <= upper + 1e-12)
    seconds = runtime_step_seconds(directory, np.zeros((2, 3, plant.n_y)))
    assert seconds.shape == (2, 3) and np.all(seconds > 0)


def test_the_report_section_states_the_summary(deployable):
    summary, _directory, _stores = deployable
    text = "\n".join(deployable_markdown(summary))
    assert f"| deployable output feedback | {summary['mean_J']:.3f} |" in text
    assert f"On {summary['scenarios']} validation scenarios it " in text
    low, high = summary["replay_minus_J_ci"]
    verdict = "beats" if low > 0 else ("loses to" if high < 0 else "does not beat, at 95 %,")
    assert f"it {verdict} the nominal replay" in text


@pytest.mark.parametrize(
    ("interval", "verdict"),
    [((0.1, 0.3), "beats"), ((-0.3, -0.1), "loses to"), ((-0.1, 0.1), "does not beat, at 95 %,")],
)
def test_the_verdict_follows_the_interval(deployable, interval, verdict):
    summary = {**deployable[0], "replay_minus_J_ci": list(interval)}
    assert f"it {verdict} the nominal replay" in "\n".join(deployable_markdown(summary))


def test_the_c_library_carries_the_footprints_forest_and_the_python_runtime_the_designs(deployable):
    """The C library is built from the same design and samples with NATIVE_TREES trees of at
    most NATIVE_LEAVES leaves; the skops model keeps the design's forest; the report says so."""
    import json

    from learning.learners import NATIVE_LEAVES, NATIVE_TREES

    summary, directory, _stores = deployable
    native = summary["native"]
    if "skipped" in native:
        pytest.skip(native["skipped"])
    recorded = json.loads((directory / "native" / "native.json").read_text())
    assert recorded["forest"] == native["forest"]
    assert native["forest"]["trees"] == NATIVE_TREES
    assert 0 < native["forest"]["leaves"] <= NATIVE_TREES * NATIVE_LEAVES
    assert len(load_controller(directory).estimator.estimators_) == 5  # the design's
    text = "\n".join(deployable_markdown(summary))
    assert f"its forest {NATIVE_TREES} trees of {native['forest']['leaves']} leaves in all" in text


def test_the_report_states_the_c_librarys_own_worst_step_against_its_median(deployable):
    summary, _directory, _stores = deployable
    native = summary["native"]
    if "skipped" in native:
        pytest.skip(native["skipped"])
    times = native["step_seconds"]
    assert 0 < times["least_cpu_median_s"] <= times["least_cpu_max_s"] <= times["cpu_max_s"]
    ratio = times["least_cpu_max_s"] / times["least_cpu_median_s"]
    text = "\n".join(deployable_markdown(summary))
    assert f"least CPU time of {times['repeats']} runs from the same state" in text
    assert f"({ratio:.1f}x the median;" in text


def test_the_bounded_python_runtime_runs_the_c_librarys_restarts_within_its_budget(deployable):
    """bounded_runtime: the exported directory in Python with native.json's schedule; no step
    calls the rollout's chunk more than the budget allows, and its inputs stay in U."""
    import json

    from learning.native import bounded_runtime

    summary, directory, _stores = deployable
    if "skipped" in summary["native"]:
        pytest.skip(summary["native"]["skipped"])
    recorded = json.loads((directory / "native" / "native.json").read_text())
    runtime = bounded_runtime(directory)
    assert list(runtime.filter.kalman.anchor_steps) == recorded["kalman"]["anchor_steps"] != []
    assert runtime.filter.restart.describe() == recorded["restart"]
    calls = []
    chunk = runtime.filter.functions["nat_map_chunk"]

    class Counted:
        def call(self, arguments):
            calls.append(1)
            return chunk.call(arguments)

    runtime.filter.functions["nat_map_chunk"] = Counted()
    plant = get_model("van_der_pol")
    lower, upper = np.asarray(plant.input_lower), np.asarray(plant.input_upper)
    per_step = []
    for k in range(recorded["horizon"]):
        before = len(calls)
        u = runtime.step(np.full(plant.n_y, 0.1 + 0.01 * np.sin(k)))
        per_step.append(len(calls) - before)
        assert np.all(u >= lower - 1e-12) and np.all(u <= upper + 1e-12)
    assert max(per_step) == recorded["restart"]["budget"]
