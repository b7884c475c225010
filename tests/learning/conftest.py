"""A tiny exported controller of the reactor, for the loader's tests: a 3-tree forest on
synthetic windows (M = 3), sealed as export writes it."""

from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier

from learning.learners import FittedController
from plants.labels import PAPER_BINS

M = 3


def tiny_reactor_controller(model_name: str | None = "parallel_reactor") -> FittedController:
    rng = np.random.default_rng(0)
    windows = rng.uniform(0, 0.2, size=(300, M + 1))
    u = np.where(windows[:, 0] > windows[:, M], 0.449, np.where(windows[:, 1] > 0.15, 0.11, 0.049))
    forest = RandomForestClassifier(n_estimators=3, max_leaf_nodes=8, random_state=0).fit(
        windows, PAPER_BINS.classify(u)
    )
    controller = FittedController(
        estimator=forest,
        learner="rf_classifier",
        target_kind="classes",
        M=M,
        bins=PAPER_BINS,
        input_lower=np.array([0.049]),
        input_upper=np.array([0.449]),
    )
    return replace(controller, model_name=model_name)


@pytest.fixture(scope="session")
def exported_reactor(tmp_path_factory):
    """The pristine directory; copy it (:func:`fresh_copy`) before changing anything."""
    from learning.export import export_controller

    return export_controller(
        tiny_reactor_controller(), tmp_path_factory.mktemp("exported") / "ctl", output_names=["x2"], dt=0.02
    )


def fresh_copy(source, tmp_path, name="ctl"):
    target = tmp_path / name
    shutil.copytree(source, target)
    return target
