"""A controller directory is data, never code (issue 28, item 1): the exploits of the
issue reproduced and refused at load, in one line, before anything runs."""

from __future__ import annotations

import io
import json
import os
import zipfile
from dataclasses import replace

import numpy as np
import pytest
import skops.io
from sklearn.datasets import dump_svmlight_file
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import FunctionTransformer

from learning.export import OutputFeedback, load_controller
from learning.learners import LEARNERS, PolicyDesign, fit_policy
from learning.safe_estimator import ALLOWED_NODES, ALLOWED_TYPES, node_types
from learning.sealed_directory import seal_directory
from tests.learning.conftest import fresh_copy, tiny_reactor_controller

OLD_PREFIXES = ("sklearn.", "numpy.")  # the loader's rule before: any type under these


def one_line_refusal(directory, match: str, **kwargs) -> str:
    with pytest.raises(ValueError, match=match) as refused:
        load_controller(directory, **kwargs)
    message = str(refused.value)
    assert "\n" not in message and len(message) < 500, message
    return message


def _written_nodes(estimator) -> tuple[set, set]:
    data = skops.io.dumps(estimator)
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        schema = json.loads(archive.read("schema.json"))
    return node_types(schema), set(skops.io.get_untrusted_types(data=data))


@pytest.mark.slow  # about 40 s on 2 loaded cores: eleven fits
def test_the_allow_list_is_exactly_what_every_learner_writes():
    """Every learner fitted on 2 and 3 classes (a regressor on one and two inputs), and the
    deployable policy: the nodes they write are the allow-list, no more, no less."""
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(80, 4))
    written, untrusted = set(), set()
    for spec in LEARNERS.values():
        if spec.target_kind == "classes":
            targets = [1 + (x[:, 0] > 0.5), 1 + (x[:, 0] > 0.3) + (x[:, 1] > 0.6)]
        else:
            targets = [0.4 * x[:, 0], 0.4 * x[:, :2]]
        for target in targets:
            estimator = spec.factory(0)
            # A few iterations write the same node types as many, in a fraction of the time.
            estimator.set_params(**{k: 5 for k in estimator.get_params() if k.endswith("max_iter")})
            nodes, flagged = _written_nodes(estimator.fit(x, target))
            written |= nodes
            untrusted |= flagged
    policy = fit_policy(
        x,
        0.4 * x[:, :2],
        design=PolicyDesign(trees=2, leaves=4),
        model_name="cstr",
        input_lower=(0, 0),
        input_upper=(1, 1),
    )
    nodes, flagged = _written_nodes(policy.estimator)
    assert written | nodes == ALLOWED_NODES
    assert untrusted | flagged <= ALLOWED_TYPES
    assert not any("FunctionTransformer" in name or loader == "FunctionNode" for loader, name in ALLOWED_NODES)


def test_function_transformer_that_writes_a_file_is_refused(exported_reactor, tmp_path):
    """The issue's second exploit: a Pipeline whose FunctionTransformer is
    sklearn.datasets.dump_svmlight_file writes a file of the attacker's choosing at the
    first step.  Reproduced under the old rule, then refused by the loader."""
    marker = tmp_path / "written-by-step"
    windows = np.zeros((4, 4))
    writer = FunctionTransformer(dump_svmlight_file, kw_args={"y": [0, 0, 0, 0], "f": str(marker)}).fit(windows)
    evil = make_pipeline(writer, tiny_reactor_controller().estimator)
    data = skops.io.dumps(evil)
    untrusted = skops.io.get_untrusted_types(data=data)
    assert all(name.startswith(OLD_PREFIXES) for name in untrusted)  # the old loader accepted it
    with pytest.raises(Exception):  # noqa: B017 - after writing the file the pipeline has no predictor
        skops.io.loads(data, trusted=untrusted).predict(windows)
    assert marker.exists()  # so the old path ran the attacker's function at step
    marker.unlink()
    directory = fresh_copy(exported_reactor, tmp_path)
    (directory / "model.skops").write_bytes(data)
    seal_directory(directory)  # the attacker rewrites the manifest too
    message = one_line_refusal(directory, "FunctionTransformer")
    assert "refused without loading" in message
    assert not marker.exists()


def _numpy_only_skops(function) -> bytes:
    """A skops file of numpy names only: a numpy object whose ``predict`` is ``function``."""
    carrier = np.vectorize(np.sum)
    carrier.__dict__.clear()
    carrier.predict = function
    return skops.io.dumps(carrier)


def test_a_file_of_numpy_names_handing_runstring_to_predict_is_refused(exported_reactor, tmp_path):
    """The issue's first exploit passed the old rule because every name is under numpy.:
    here the object skops builds has numpy.testing's ``runstring`` (exec) as its predict."""
    data = _numpy_only_skops(np.testing._private.utils.runstring)
    untrusted = skops.io.get_untrusted_types(data=data)
    assert untrusted and all(name.startswith(OLD_PREFIXES) for name in untrusted)
    built = skops.io.loads(data, trusted=untrusted)  # what the old loader handed to step
    assert built.predict is np.testing._private.utils.runstring
    directory = fresh_copy(exported_reactor, tmp_path)
    (directory / "model.skops").write_bytes(data)
    seal_directory(directory)
    one_line_refusal(directory, r"numpy\.vectorize \(ObjectNode\).*not types the exporter writes")


def test_symlinks_fifos_and_oversized_files_are_refused_without_reading_them(exported_reactor, tmp_path):
    directory = fresh_copy(exported_reactor, tmp_path)
    (directory / "controller.json").unlink()
    os.symlink("/dev/zero", directory / "controller.json")
    one_line_refusal(directory, "controller.json: a symlink")
    (directory / "controller.json").unlink()
    os.mkfifo(directory / "controller.json")  # opening it for reading would block forever
    one_line_refusal(directory, r"controller.json: not a regular file \(a FIFO\)")
    (directory / "controller.json").unlink()
    (directory / "controller.json").write_bytes(b" " * (2 << 20))
    one_line_refusal(directory, "controller.json: larger than its limit")


def test_the_manifest_names_a_missing_an_extra_and_a_changed_file(exported_reactor, tmp_path):
    manifest = json.loads((exported_reactor / "manifest.json").read_text())
    assert set(manifest["files"]) == {"controller.json", "model.skops"}
    directory = fresh_copy(exported_reactor, tmp_path, "extra")
    (directory / "notes.so").write_bytes(b"\x7fELF")
    one_line_refusal(directory, "notes.so: a file the manifest does not name")
    directory = fresh_copy(exported_reactor, tmp_path, "changed")
    text = (directory / "controller.json").read_text().replace('"dt": 0.02', '"dt": 0.03')
    (directory / "controller.json").write_text(text)
    one_line_refusal(directory, r"controller.json: its SHA-256 differs")
    directory = fresh_copy(exported_reactor, tmp_path, "missing")
    (directory / "model.skops").unlink()
    one_line_refusal(directory, "model.skops: named by the manifest but missing")
    directory = fresh_copy(exported_reactor, tmp_path, "unsealed")
    (directory / "manifest.json").unlink()
    one_line_refusal(directory, "manifest.json: missing")


def _edited(exported_reactor, tmp_path, name, **fields):
    directory = fresh_copy(exported_reactor, tmp_path, name)
    description = json.loads((directory / "controller.json").read_text())
    for key, value in fields.items():
        if isinstance(value, dict) and isinstance(description.get(key), dict):
            description[key] = {**description[key], **value}
        else:
            description[key] = value
    (directory / "controller.json").write_text(json.dumps(description))
    seal_directory(directory)
    return directory


@pytest.mark.parametrize(
    ("name", "fields", "match"),
    [
        (
            "wide",
            {"input_upper": [10.0], "bins": {"values": [0.049, 0.11, 5.0]}},
            r"input_upper: must equal \[0.449\], the bounds of plant 'parallel_reactor'; got \[10.0\]",
        ),
        ("nan", {"input_upper": [float("nan")]}, r"input_upper.0: Input should be a finite number"),
        ("huge_m", {"M": 1_000_000_000}, r"M: Input should be less than or equal to 10000"),
        ("long_m", {"M": 300}, r"M: must be in 0..250 \(the horizon N of plant 'parallel_reactor'\), got 300"),
        (
            "other_plant",
            {"model": "van_der_pol"},
            r"input_lower: must equal \[-1.0\], the bounds of plant 'van_der_pol'",
        ),
        ("features", {"M": 4}, r"n_features_in_ must be 5 \(what the feature map makes\), got 4"),
        (
            "outputs",
            {"output_names": ["x1"]},
            r"output_names: must be \['x2'\], the outputs of plant 'parallel_reactor'",
        ),
        ("bins", {"bins": {"values": [0.049, 0.11, 0.5]}}, r"bins: class values of input 0 must lie in"),
        ("string_m", {"M": "3"}, r"M: Input should be a valid integer"),
        ("learner", {"learner": "pickle"}, r"learner: .*must be one of"),
        ("policy", {"measurement_policy": "ignore"}, r"measurement_policy: Input should be 'hold' or 'raise'"),
    ],
)
def test_controller_json_is_checked_against_its_plant_before_anything_is_built(
    exported_reactor, tmp_path, name, fields, match
):
    one_line_refusal(_edited(exported_reactor, tmp_path, name, **fields), match)


def test_unknown_filter_keys_and_a_wrong_feature_map_are_refused(exported_reactor, tmp_path):
    kalman = {"sigma_y": 0.05, "exec": "import os"}
    feature_map = {"name": "estimate+clock", "M": 0, "kalman": kalman}
    one_line_refusal(_edited(exported_reactor, tmp_path, "k", feature_map=feature_map), r"unknown key 'exec'")
    feature_map = {"name": "oracle", "M": 0, "kalman": {}}
    one_line_refusal(
        _edited(exported_reactor, tmp_path, "f", feature_map=feature_map), r"feature_map.name: Input should be"
    )


def test_the_exported_controller_loads_and_steps_inside_the_bounds(exported_reactor):
    controller = load_controller(exported_reactor)
    assert controller.model_name == "parallel_reactor" and controller.measurement_policy == "hold"
    runtime = OutputFeedback(controller)
    for y in np.random.default_rng(3).uniform(0, 0.2, size=20):
        u = runtime.step(y)
        assert np.isfinite(u).all() and 0.049 <= u[0] <= 0.449
    reference = tiny_reactor_controller()
    windows = np.random.default_rng(4).uniform(0, 0.2, size=(50, 4))
    np.testing.assert_array_equal(controller(windows), reference(windows))


def _export_estimator(estimator, tmp_path, name, **fields):
    from learning.export import export_controller

    return export_controller(
        replace(tiny_reactor_controller(), estimator=estimator, **fields), tmp_path / name, output_names=["x2"], dt=0.02
    )


def test_a_tree_that_points_out_of_itself_is_refused_before_sklearn_walks_it(tmp_path):
    forest = tiny_reactor_controller().estimator
    state = forest.estimators_[1].tree_.__getstate__()
    state["nodes"]["left_child"][0] = 10**6  # sklearn's apply would read past the node array
    forest.estimators_[1].tree_.__setstate__(state)
    one_line_refusal(
        _export_estimator(forest, tmp_path, "oob"), "tree 1 has a node whose children or feature are out of range"
    )


def test_a_regressor_with_leaves_outside_the_bounds_is_refused(tmp_path):
    from sklearn.ensemble import RandomForestRegressor

    windows = np.random.default_rng(0).uniform(0, 0.2, size=(50, 4))
    forest = RandomForestRegressor(n_estimators=2, max_leaf_nodes=4, random_state=0).fit(windows, 5 * windows[:, 0])
    directory = _export_estimator(forest, tmp_path, "wide", learner="rf_regressor", target_kind="inputs", bins=None)
    one_line_refusal(directory, r"tree 0 has leaf inputs outside \[\[0.049\], \[0.449\]\]")


def _forest_with_leaves_on_the_bounds(offset: float):
    """A regressor whose first leaf lies ``offset`` past U's upper bound, its second as far
    below the lower: a mean of training inputs on a bound rounds a few ulps past it."""
    from sklearn.ensemble import RandomForestRegressor

    windows = np.random.default_rng(0).uniform(0, 0.2, size=(50, 4))
    inputs = np.where(windows[:, 0] > 0.1, 0.449, 0.049)
    forest = RandomForestRegressor(n_estimators=2, max_leaf_nodes=4, random_state=0).fit(windows, inputs)
    tree = forest.estimators_[0].tree_
    state = tree.__getstate__()
    leaves = np.flatnonzero(state["nodes"]["left_child"] == -1)
    state["values"][leaves[0]] = 0.449 + offset
    state["values"][leaves[1]] = 0.049 - offset
    tree.__setstate__(state)
    return forest


def test_a_regressor_whose_leaves_round_past_the_bounds_loads_and_steps_inside_them(tmp_path):
    """reproduce --scale quick's forest had leaves at 0.44900000000000007: the mean of inputs
    on the bound, rounded.  That is not a tampered forest: it loads, and its inputs stay in U."""
    forest = _forest_with_leaves_on_the_bounds(np.spacing(0.449))
    directory = _export_estimator(forest, tmp_path, "rounded", learner="rf_regressor", target_kind="inputs", bins=None)
    feedback = OutputFeedback(load_controller(directory))
    inputs = np.array([feedback.step(value) for value in np.linspace(0.0, 0.2, 30)])
    assert np.all((inputs >= 0.049) & (inputs <= 0.449))
    far = _forest_with_leaves_on_the_bounds(1e-6)
    one_line_refusal(
        _export_estimator(far, tmp_path, "far", learner="rf_regressor", target_kind="inputs", bins=None),
        r"tree 0 has leaf inputs outside",
    )


class _NotANumber:
    """An estimator that answers NaN: what the load's checks exclude, here built by hand."""

    n_features_in_ = 4

    def predict(self, features):
        return np.full(len(features), np.nan)


def test_step_never_returns_a_non_finite_input_it_raises_instead():
    from learning.controller_schema import InputOutOfBounds

    controller = replace(
        tiny_reactor_controller(), estimator=_NotANumber(), learner="rf_regressor", target_kind="inputs"
    )
    with pytest.raises(InputOutOfBounds, match=r"^step: input \[nan\] outside \[\[0.049\], \[0.449\]\]; not applied$"):
        OutputFeedback(controller).step(0.1)


def test_a_clocked_window_controller_steps_as_in_the_closed_loop_and_its_format_2_export_loads(reactor, tmp_path):
    """The clock k is the last feature (WindowFeedback(clock=True)); format 2 recorded it
    under ``training`` only, which a resealed format-2 directory still says."""
    from sklearn.ensemble import RandomForestClassifier

    from closed_loop.controllers import WindowFeedback, simulate_controllers
    from learning.export import export_controller
    from plants.labels import PAPER_BINS
    from plants.sampling import draw_scenarios

    rng = np.random.default_rng(1)
    features = np.c_[rng.uniform(0, 0.2, size=(300, 4)), rng.integers(0, 30, size=300)]
    labels = PAPER_BINS.classify(np.where(features[:, 4] > 12, 0.449, 0.049))
    forest = RandomForestClassifier(n_estimators=3, max_leaf_nodes=8, random_state=0).fit(features, labels)
    controller = replace(tiny_reactor_controller(), estimator=forest)
    directory = export_controller(controller, tmp_path / "ctl", output_names=["x2"], dt=0.02, training={"clock": True})
    description = json.loads((directory / "controller.json").read_text())
    del description["clock"]
    (directory / "controller.json").write_text(json.dumps({**description, "format_version": 2}))
    seal_directory(directory)
    loaded = load_controller(directory)
    assert loaded.clock
    draws = draw_scenarios(reactor, 0, range(1))
    batch = simulate_controllers(
        reactor, [WindowFeedback("c", controller, 3, clock=True)], draws.x0, draws.w, horizon=25
    )["c"]
    runtime = OutputFeedback(loaded)
    np.testing.assert_array_equal([runtime.step(y) for y in batch.y[0, :25]], batch.u[0])
    assert len(np.unique(batch.u)) == 2  # the clock decides: both classes are applied
