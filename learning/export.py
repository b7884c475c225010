"""Exported controllers: a directory of data a user runs on their own plant.

A controller directory holds

* ``model.skops``: the fitted scikit-learn estimator in skops' format, loaded as data
  (:mod:`learning.safe_estimator`: exactly the types the learners write, no callable);
* ``controller.json``: everything needed to use it: the feature map (the paper's
  window of length M, or an on-line estimator's (x, w) estimate and the clock, with the
  estimator's settings) and the feature order, the output names, the sampling period,
  input bounds, the class values of a classifier, the warm-up policy, the measurement
  policy, the plant (its registry name; for a ``module:attr`` plant also that name and
  the SHA-256 of its file) and the campaign that trained it;
* ``manifest.json``: the size and SHA-256 of every other file
  (:mod:`learning.sealed_directory`), written last.

:func:`load_controller` reads the directory as data: plain bounded files matching the
manifest, ``controller.json`` checked on its own and against its plant before anything
is built (:mod:`learning.controller_schema`), then the estimator checked against it.  An
estimator is rebuilt from its settings and the plant; no code comes from the directory,
and a ``module:attr`` plant is imported only when the caller names it.

:class:`OutputFeedback` is the runtime of every exported controller: feed it one
measurement per sampling period with :meth:`OutputFeedback.step`, apply the input it
returns.  A bad reading (not a number, not finite, beyond float32's range, or of the wrong
shape) never enters the window or the filter; the controller's ``measurement_policy``
says what happens instead: ``hold`` the last input (counted in ``bad_readings``) or
``raise`` a one-line :class:`MeasurementError`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import skops.io

from closed_loop.features import FeatureMap, OnlineFeatures
from learning.controller_schema import (
    FORMAT_VERSION,
    MEASUREMENT_POLICIES,
    ControllerDescription,
    ControllerRefused,
    bins_of,
    check_against_plant,
    check_estimator,
    checked_input,
    expected_features,
    parse_description,
)
from learning.learners import FittedController
from learning.safe_estimator import load_estimator
from learning.sealed_directory import read_sealed_directory, seal_directory
from plants.model import (
    TRUSTED_MODELS_ENV,
    PlantModel,
    get_model,
    module_file_sha256,
    module_source,
    trust_model,
    trusted_models,
)


@dataclass
class ExportedController(FittedController):
    """A loaded controller: the fitted feedback and what its directory says of its use."""

    output_names: tuple[str, ...] = ()
    measurement_policy: str = "hold"
    clock: bool = False
    warmup: str = "pad"


def export_controller(
    controller: FittedController,
    directory,
    *,
    output_names,
    dt: float,
    warmup: str = "pad",
    training: dict | None = None,
    measurement_policy: str = "hold",
    seal: bool = True,
) -> Path:
    """Write ``controller`` to ``directory`` (model.skops, controller.json, manifest.json).

    ``measurement_policy``: what :class:`OutputFeedback` does with a bad reading, ``hold``
    (the last input, counted) or ``raise`` (:class:`MeasurementError`).  ``seal=False``
    leaves the manifest to a caller that adds files of its own, then seals once."""
    if measurement_policy not in MEASUREMENT_POLICIES:
        raise ValueError(
            f"measurement_policy: must be one of {', '.join(MEASUREMENT_POLICIES)}, got {measurement_policy!r}"
        )
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    skops.io.dump(controller.estimator, directory / "model.skops")
    description = _description(controller, output_names, dt, warmup, training or {}, measurement_policy)
    (directory / "controller.json").write_text(json.dumps(description, indent=2))
    if seal:
        seal_directory(directory)  # last: it covers every file written above (and by any exporter before it)
    return directory


def _description(controller, output_names, dt, warmup, training, measurement_policy) -> dict:
    model_name, source = controller.model_name, None
    if model_name is not None and ":" in model_name:  # named by its module: record the plant's name and the module
        model_name, source = get_model(model_name).name, model_name
    elif model_name is not None:
        source = module_source(model_name)
    feature_map = controller.feature_map
    return {
        "format_version": FORMAT_VERSION,
        "learner": controller.learner,
        "target_kind": controller.target_kind,
        "M": controller.M,
        "output_names": list(output_names),
        "feature_order": "newest first: [y_k, y_(k-1), ..., y_(k-M)], outputs inner"
        + (", then [u_(k-1), ..., u_(k-M)], inputs inner" if controller.past_inputs else "")
        + (", then the step k" if training.get("clock") else ""),
        "past_inputs": controller.past_inputs,
        "clock": bool(training.get("clock", False)),
        "dt": dt,
        "input_lower": controller.input_lower.tolist(),
        "input_upper": controller.input_upper.tolist(),
        "bins": None if controller.bins is None else controller.bins.to_dict(),
        "warmup": warmup,
        "feature_map": None if feature_map is None else feature_map.describe(),
        "model": model_name,
        "model_source": source,
        "model_sha256": None if source is None else module_file_sha256(source),
        "measurement_policy": measurement_policy,
        "training": training,
        "scores": [
            {"split": s.split, "metric": s.metric, "train": s.train_score, "test": s.test_score}
            for s in controller.scores
        ],
    }


def load_controller(directory, *, trust_plant: str | None = None) -> ExportedController:
    """Load an exported controller as data, refusing in one ``ValueError`` line anything
    the exporter does not write.

    ``trust_plant``: the ``module:attr`` of a user's plant the controller was built on
    (or list it in ``MPC_FACTORY_TRUSTED_MODELS``); its file must hash as at export."""
    return controller_from_files(read_sealed_directory(directory), trust_plant=trust_plant)


def controller_from_files(files: dict[str, bytes], *, trust_plant: str | None = None) -> ExportedController:
    """:func:`load_controller` on the files :func:`read_sealed_directory` returned, for a caller
    that reads other files of the same directory from the same verified read."""
    for name in ("controller.json", "model.skops"):
        if name not in files:
            raise ControllerRefused(f"{name}: missing from the manifest")
    description = parse_description(files["controller.json"])
    plant = _plant(description, trust_plant)
    if plant is not None:
        check_against_plant(description, plant)
    estimator = load_estimator(files["model.skops"])
    check_estimator(description, estimator, plant)
    controller = _controller(description, estimator)
    _probe(controller, description, plant)
    return controller


def _plant(description: ControllerDescription, trust_plant: str | None) -> PlantModel | None:
    """The plant the description names, a module plant only when trusted and unchanged."""
    if description.model is None:
        return None
    source = description.model_source
    if source is None:
        return get_model(description.model)  # a registered plant (a module:attr name: get_model's own trust rule)
    if trust_plant != source and source not in trusted_models():
        raise ControllerRefused(
            f"model_source: plant {description.model!r} is code to import ({source}); load it with "
            f"load_controller(directory, trust_plant={source!r}) or list it in {TRUSTED_MODELS_ENV}"
        )
    digest, recorded = module_file_sha256(source), str(description.model_sha256)
    if digest != recorded:
        raise ControllerRefused(
            f"model_sha256: {source}'s file hashes {digest[:12]}..., not {recorded[:12]}... "
            "as at export; re-export the controller with this plant, or restore its file"
        )
    trust_model(source)  # the caller named it
    plant = get_model(source)
    if plant.name != description.model:
        raise ControllerRefused(f"model: {source} is plant {plant.name!r}, not {description.model!r}")
    return plant


def _controller(description: ControllerDescription, estimator) -> ExportedController:
    feature_map = None
    if description.feature_map is not None:
        fm = description.feature_map
        feature_map = FeatureMap(fm.name, M=fm.M, kalman=fm.settings())
    return ExportedController(
        estimator=estimator,
        learner=description.learner,
        target_kind=description.target_kind,
        M=description.M,
        bins=bins_of(description),
        input_lower=np.asarray(description.input_lower, dtype=float),
        input_upper=np.asarray(description.input_upper, dtype=float),
        past_inputs=description.past_inputs,
        feature_map=feature_map,
        model_name=description.model,
        output_names=tuple(description.output_names),
        measurement_policy=description.measurement_policy,
        clock=description.clock,
        warmup=description.warmup,
    )


def _probe(controller: ExportedController, description: ControllerDescription, plant) -> None:
    """One prediction at zero features: a model that cannot predict is refused at load."""
    try:
        u = controller(np.zeros((1, expected_features(description, plant))))[0]
    except Exception as error:  # noqa: BLE001 - whatever the estimator raises, the load fails in one line
        raise ControllerRefused(f"model.skops: cannot predict ({type(error).__name__})") from None
    checked_input(u, controller.input_lower, controller.input_upper)


class MeasurementError(ValueError):
    """A reading the controller cannot use, under the ``raise`` measurement policy."""


@dataclass
class OutputFeedback:
    """Stateful runtime of a controller on a real plant, one scenario: with the ``pad``
    warm-up for window controllers (missing outputs are y_0; missing past inputs, the
    middle of U); through its estimator for a controller with a feature map.

    ``measurement_policy``: the controller's own (``hold`` for one not loaded from a
    directory) unless given.  Under ``hold`` a bad reading is counted in
    ``bad_readings``, the last input is applied again (the middle of U before any), and
    the window (or the filter) takes the last good reading in its place, so the
    window stays one reading per sampling period; before any good reading nothing enters."""

    controller: FittedController
    measurement_policy: str | None = None

    def __post_init__(self) -> None:
        self._policy = self.measurement_policy or getattr(self.controller, "measurement_policy", "hold")
        if self._policy not in MEASUREMENT_POLICIES:
            raise ValueError(
                f"measurement_policy: must be one of {', '.join(MEASUREMENT_POLICIES)}, got {self._policy!r}"
            )
        self._lower = np.asarray(self.controller.input_lower, dtype=float)
        self._upper = np.asarray(self.controller.input_upper, dtype=float)
        self._middle = 0.5 * (self._lower + self._upper)
        feature_map = self.controller.feature_map
        self._online: OnlineFeatures | None = None
        self._plant = None
        if feature_map is not None and not feature_map.name.startswith("window"):
            if feature_map.needs_state_and_w:
                raise ValueError("feature_map: state+w+clock reads the true state and w; it is no output feedback")
            if self.controller.model_name is None:
                raise ValueError("model: a controller with a feature map must name its plant")
            self._plant = get_model(self.controller.model_name)
            self._online = OnlineFeatures(feature_map, self._plant)
        self.n_outputs = self._count_outputs()
        self.reset()

    def _count_outputs(self) -> int:
        names = getattr(self.controller, "output_names", ())
        if names:
            return len(names)
        if self._plant is not None:
            return self._plant.n_y
        n_features = getattr(self.controller.estimator, "n_features_in_", None)
        M, n_u = self.controller.M, self._lower.size
        if n_features is None:
            raise ValueError("controller: its estimator does not say how many features it reads")
        window = n_features - int(self._clock) - (M * n_u if self.controller.past_inputs else 0)
        return window // (M + 1)

    @property
    def _clock(self) -> bool:
        feature_map = self.controller.feature_map
        return bool(getattr(self.controller, "clock", False)) or (
            feature_map is not None and feature_map.name == "window+clock"
        )

    def reset(self) -> None:
        """Forget the past: the next :meth:`step` is k = 0."""
        self._outputs: list[np.ndarray] = []
        self._inputs: list[np.ndarray] = []
        self._k = 0
        self.bad_readings = 0
        if self._online is not None:
            self._online.start(1)

    def reading(self, y) -> np.ndarray | None:
        """y as a float vector of the outputs, or None when it is a bad reading."""
        if y is None or isinstance(y, (str, bytes)):
            return None
        try:
            value = np.atleast_1d(np.asarray(y))
        except (ValueError, TypeError):
            return None
        if value.dtype.kind not in "iuf" or value.shape != (self.n_outputs,):
            return None
        value = value.astype(float)
        limit = float(np.finfo(np.float32).max)  # the trees compare in float32: beyond it is no reading
        return value if np.all(np.isfinite(value)) and np.all(np.abs(value) <= limit) else None

    def step(self, y) -> np.ndarray:
        """Take the measurement y_k, return u_k (and remember it)."""
        value = self.reading(y)
        if value is None:
            if self._policy == "raise":
                raise MeasurementError(
                    f"y: step {self._k} read {_describe(y)}, not {self.n_outputs} finite number(s) (policy: raise)"
                )
            self.bad_readings += 1
            if not self._outputs:  # nothing good yet: wait at the middle of U, the clock not started
                return self._middle.copy()
            value = self._outputs[-1]
            u = self._inputs[-1] if self._inputs else self._middle
            self._advance(value, u)
            return u.copy()
        u = self._estimator_input(value) if self._online is not None else self._window_input(value)
        u = checked_input(np.asarray(u, dtype=float).reshape(-1), self._lower, self._upper)
        self._advance(value, u, estimated=self._online is not None)
        return u.copy()

    def _advance(self, value: np.ndarray, u: np.ndarray, *, estimated: bool = False) -> None:
        """Record the reading and the input of this step; feed the filter when it has not been."""
        if self._online is not None and not estimated:
            self._online.from_estimate(self._k, value[None], self._inputs[-1][None] if self._k > 0 else None)
        self._outputs.append(value)
        self._inputs.append(u)
        self._k += 1

    def _window_input(self, value: np.ndarray) -> np.ndarray:
        controller, M = self.controller, self.controller.M
        warmup = getattr(controller, "warmup", "pad")
        if self._k < M and warmup in ("upper", "lower"):
            return self._upper if warmup == "upper" else self._lower
        recent = [*self._outputs[-M:], value] if M else [value]
        features = [recent[0]] * (M + 1 - len(recent)) + recent
        features = features[::-1]
        if controller.past_inputs and M:
            applied = self._inputs[-M:]
            features += applied[::-1] + [self._middle] * (M - len(applied))
        if self._clock:
            features.append(np.array([float(self._k)]))
        return controller(np.concatenate(features)[None])[0]

    def _estimator_input(self, value: np.ndarray) -> np.ndarray:
        assert self._online is not None  # _estimator_input runs only for a controller with an estimator
        u_before = self._inputs[-1][None] if self._k > 0 else None
        features = self._online.from_estimate(self._k, value[None], u_before)
        return self.controller(features)[0]


def _describe(y) -> str:
    text = repr(y).replace("\n", " ")
    return text if len(text) <= 60 else text[:57] + "..."
