"""Exported controllers: a safe-to-load file pair a user runs on their own plant.

A controller directory holds

* ``model.skops``: the fitted scikit-learn estimator in skops' format, which is loaded
  without executing arbitrary code (only scikit-learn and numpy types are trusted);
* ``controller.json``: everything needed to use it: the feature map (the paper's
  window of length M, or an on-line estimator's (x, w) estimate and the clock, with the
  estimator's settings) and the feature order, the output names, the sampling period,
  input bounds, the class values of a classifier, the warm-up policy, and the campaign
  that trained it.  An estimator is rebuilt from its settings and the plant, named by
  its registry name (a ``module:attr`` plant only when trusted, as everywhere): no code
  comes from the directory.

:class:`OutputFeedback` is the runtime of every exported controller: feed it one
measurement per sampling period with :meth:`OutputFeedback.step`, apply the input it
returns.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import skops.io

from closed_loop.estimation import KalmanSettings
from closed_loop.features import FeatureMap, OnlineFeatures
from learning.learners import FittedController
from plants.labels import bins_from_dict
from plants.model import get_model

FORMAT_VERSION = 2  # 2: the feature map and the plant; 1 (window controllers) still loads
_TRUSTED_PREFIXES = ("sklearn.", "numpy.")


def export_controller(
    controller: FittedController,
    directory,
    *,
    output_names,
    dt: float,
    warmup: str = "pad",
    training: dict | None = None,
) -> Path:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    skops.io.dump(controller.estimator, directory / "model.skops")
    description = {
        "format_version": FORMAT_VERSION,
        "learner": controller.learner,
        "target_kind": controller.target_kind,
        "M": controller.M,
        "output_names": list(output_names),
        "feature_order": "newest first: [y_k, y_(k-1), ..., y_(k-M)], outputs inner"
        + (", then [u_(k-1), ..., u_(k-M)], inputs inner" if controller.past_inputs else ""),
        "past_inputs": controller.past_inputs,
        "dt": dt,
        "input_lower": controller.input_lower.tolist(),
        "input_upper": controller.input_upper.tolist(),
        "bins": None if controller.bins is None else controller.bins.to_dict(),
        "warmup": warmup,
        "feature_map": None if controller.feature_map is None else controller.feature_map.describe(),
        "model": controller.model_name,
        "training": training or {},
        "scores": [
            {"split": s.split, "metric": s.metric, "train": s.train_score, "test": s.test_score}
            for s in controller.scores
        ],
    }
    (directory / "controller.json").write_text(json.dumps(description, indent=2))
    return directory


def load_controller(directory) -> FittedController:
    """Load an exported controller, refusing any type outside scikit-learn and numpy."""
    directory = Path(directory)
    description = json.loads((directory / "controller.json").read_text())
    if description.get("format_version") not in (1, FORMAT_VERSION):
        raise ValueError(f"format_version: expected 1 or {FORMAT_VERSION}, got {description.get('format_version')!r}")
    model_file = directory / "model.skops"
    untrusted = skops.io.get_untrusted_types(file=model_file)
    foreign = [name for name in untrusted if not name.startswith(_TRUSTED_PREFIXES)]
    if foreign:
        raise ValueError(f"model.skops: refuses to load types outside scikit-learn/numpy: {foreign}")
    estimator = skops.io.load(model_file, trusted=untrusted)
    feature_map = description.get("feature_map")
    if feature_map is not None:
        feature_map = FeatureMap(
            feature_map["name"], M=int(feature_map["M"]), kalman=KalmanSettings(**feature_map["kalman"])
        )
        if description.get("model") is None:
            raise ValueError("model: a controller with a feature map must name its plant")
        get_model(description["model"])  # refuses an untrusted module:attr before anything runs
    return FittedController(
        estimator=estimator,
        learner=description["learner"],
        target_kind=description["target_kind"],
        M=int(description["M"]),
        bins=bins_from_dict(description["bins"]),
        input_lower=np.asarray(description["input_lower"], dtype=float),
        input_upper=np.asarray(description["input_upper"], dtype=float),
        past_inputs=bool(description.get("past_inputs", False)),
        feature_map=feature_map,
        model_name=description.get("model"),
    )


@dataclass
class OutputFeedback:
    """Stateful runtime of a controller on a real plant, one scenario: with the ``pad``
    warm-up for window controllers (missing outputs are y_0; missing past inputs, the
    middle of U); through its estimator for a controller with a feature map."""

    controller: FittedController

    def __post_init__(self) -> None:
        self._outputs: list[np.ndarray] = []
        self._inputs: list[np.ndarray] = []
        feature_map = self.controller.feature_map
        self._online: OnlineFeatures | None = None
        if feature_map is not None and not feature_map.name.startswith("window"):
            if feature_map.needs_state_and_w:
                raise ValueError("feature_map: state+w+clock reads the true state and w; it is no output feedback")
            if self.controller.model_name is None:
                raise ValueError("model: a controller with a feature map must name its plant")
            self._online = OnlineFeatures(feature_map, get_model(self.controller.model_name))
        self.reset()

    def reset(self) -> None:
        """Forget the past: the next :meth:`step` is k = 0."""
        self._outputs.clear()
        self._inputs.clear()
        self._k = 0
        if self._online is not None:
            self._online.start(1)
            self._u_before = None

    def step(self, y) -> np.ndarray:
        """Take the measurement y_k, return u_k (and remember it)."""
        if self._online is not None:
            return self._estimator_step(y)
        self._outputs.append(np.atleast_1d(np.asarray(y, dtype=float)))
        M = self.controller.M
        recent = self._outputs[-(M + 1) :]
        features = [recent[0]] * (M + 1 - len(recent)) + recent
        features = features[::-1]
        if self.controller.past_inputs and M:
            middle = 0.5 * (self.controller.input_lower + self.controller.input_upper)
            applied = self._inputs[-M:]
            features += applied[::-1] + [middle] * (M - len(applied))
        u = self.controller(np.concatenate(features)[None])[0]
        self._inputs.append(u)
        return u

    def _estimator_step(self, y) -> np.ndarray:
        y_k = np.asarray(y, dtype=float).reshape(1, -1)
        assert self._online is not None  # _estimator_step runs only for a controller with an estimator
        features = self._online.from_estimate(self._k, y_k, self._u_before if self._k > 0 else None)
        u = self.controller(features)[0]
        self._u_before = u[None]
        self._k += 1
        return u
