"""``controller.json`` checked before anything is built: its own fields (types, finite
numbers, known keys), then against the plant it names (input bounds equal to the
plant's, outputs, M within the horizon), then against the estimator (features, outputs,
classes, estimator type, a regressor's leaves inside the bounds).

Every refusal is one ``ValueError`` line naming the field and what is allowed.  What
passes gives :func:`checked_input` its guarantee: a classifier's inputs are class values
inside the bounds, a forest regressor's are averages of leaf values inside the bounds
(up to the rounding of a leaf's own average, :data:`LEAF_ROUNDING`; the runtime clips the
forest's mean to U, as sklearn's sums round), so an input outside the plant's bounds (or
not finite) cannot be returned; it is still checked at every step.
"""

from __future__ import annotations

import json
import math
from dataclasses import fields
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from sklearn.base import is_classifier
from sklearn.ensemble import RandomForestRegressor
from sklearn.pipeline import Pipeline

from closed_loop.estimation import KalmanSettings
from closed_loop.features import FEATURE_MAPS
from learning.learners import LEARNERS
from plants.labels import bins_from_dict
from plants.model import PlantModel

FORMAT_VERSION = 3  # 3: sealed (manifest.json), checked against its plant, a measurement policy
#: The longest window a controller without a named plant may declare (with a plant: its horizon).
MAX_WINDOW = 10_000
MAX_SIZE = 64  # outputs or inputs
POLICY_LEARNER = "rf_policy"
MEASUREMENT_POLICIES = ("hold", "raise")
WARMUPS = ("pad", "upper", "lower", "none")
KALMAN_KEYS = tuple(f.name for f in fields(KalmanSettings))
_DEFAULT_KALMAN = KalmanSettings()

Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Names = Annotated[list[Annotated[str, Field(strict=True, max_length=200)]], Field(min_length=1, max_length=MAX_SIZE)]
Bounds = Annotated[list[Number], Field(min_length=1, max_length=MAX_SIZE)]


class ControllerRefused(ValueError):
    """controller.json does not describe a controller the exporter writes (one line)."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True, strict=True, allow_inf_nan=False)


class FeatureMapField(_Strict):
    name: Literal[FEATURE_MAPS]  # type: ignore[valid-type]
    M: Annotated[int, Field(ge=0, le=MAX_WINDOW)]
    kalman: dict[str, Any]

    @field_validator("kalman")
    @classmethod
    def _known_keys(cls, kalman: dict) -> dict:
        unknown = sorted(set(kalman) - set(KALMAN_KEYS))
        if unknown:
            raise ValueError(f"unknown key {unknown[0]!r}; known: {', '.join(KALMAN_KEYS)}")
        return kalman

    def settings(self) -> KalmanSettings:
        kalman = dict(self.kalman)
        for name, value in kalman.items():
            default = getattr(_DEFAULT_KALMAN, name)  # a JSON value of the default's type is what describe() writes
            allowed = {tuple: (list,), str: (str,), int: (int,), float: (int, float)}[type(default)]
            items = value if isinstance(value, list) else []
            if not isinstance(value, allowed) or isinstance(value, bool) or any(type(k) is not int for k in items):
                raise ValueError(f"feature_map.kalman.{name}: must be like {default!r}, got {_short(value)}")
        try:
            return KalmanSettings(**kalman)
        except ValueError as error:
            raise ValueError(f"feature_map.kalman.{error}") from None


class ControllerDescription(_Strict):
    """The fields of ``controller.json`` a loader reads (``training`` and ``scores`` are
    kept as written, for the reader)."""

    format_version: Literal[1, 2, 3]
    learner: Annotated[str, Field(max_length=100)]
    target_kind: Literal["classes", "inputs"]
    M: Annotated[int, Field(ge=0, le=MAX_WINDOW)]
    output_names: Names
    past_inputs: bool = False
    clock: bool = False
    dt: Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
    input_lower: Bounds
    input_upper: Bounds
    bins: dict[str, Any] | None = None
    warmup: Literal[WARMUPS] = "pad"  # type: ignore[valid-type]
    feature_map: FeatureMapField | None = None
    model: Annotated[str, Field(max_length=300)] | None = None
    model_source: Annotated[str, Field(pattern=r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")] | None = None
    model_sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")] | None = None
    measurement_policy: Literal[MEASUREMENT_POLICIES] = "hold"  # type: ignore[valid-type]

    @field_validator("learner")
    @classmethod
    def _known_learner(cls, learner: str) -> str:
        if learner not in LEARNERS and learner != POLICY_LEARNER:
            raise ValueError(f"must be one of {', '.join([*LEARNERS, POLICY_LEARNER])}")
        return learner

    @model_validator(mode="after")
    def _consistent(self) -> ControllerDescription:
        lower, upper = np.asarray(self.input_lower), np.asarray(self.input_upper)
        if lower.shape != upper.shape or not np.all(lower < upper):
            raise ValueError(
                f"input_lower < input_upper, one pair per input; got {self.input_lower}, {self.input_upper}"
            )
        if (self.model_source is None) != (self.model_sha256 is None) or (self.model_source and not self.model):
            raise ValueError("model, model_source, model_sha256: a module plant needs all three")
        if self.feature_map is not None and self.model is None:
            raise ValueError("model: a controller with a feature map must name its plant")
        if self.target_kind == "classes" and self.bins is None:
            raise ValueError("bins: a classifier's controller needs the classes' input values")
        return self


def parse_description(data: bytes) -> ControllerDescription:
    """``controller.json``'s bytes, checked on their own, or a one-line ControllerRefused."""
    try:
        raw = json.loads(data)
    except (ValueError, RecursionError) as error:
        raise ControllerRefused(f"controller.json: not JSON ({type(error).__name__})") from None
    if not isinstance(raw, dict):
        raise ControllerRefused("controller.json: must be a JSON object")
    training = raw.get("training")
    if "clock" not in raw and isinstance(training, dict) and training.get("clock") is True:
        raw["clock"] = True  # format 2 wrote a clocked window's clock under training only
    try:
        description = ControllerDescription.model_validate(raw)
        if description.feature_map is not None:
            description.feature_map.settings()
        bins_of(description)
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "controller.json"
        raise ControllerRefused(f"{where}: {_one_line(first['msg'])} (got {_short(first.get('input'))})") from None
    except (ValueError, TypeError) as error:
        raise ControllerRefused(_one_line(str(error))) from None
    return description


def _one_line(text: str) -> str:
    return " ".join(text.split())[:400]


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def bins_of(description: ControllerDescription):
    """The classes' input values, each inside the declared bounds, one set per input."""
    if description.bins is None:
        return None
    try:
        bins = bins_from_dict(description.bins)
    except (KeyError, TypeError, ValueError, IndexError):
        raise ValueError("bins: must be {'thresholds': [...], 'values': [...]} or {'per_input': [...]}") from None
    assert bins is not None  # bins_from_dict maps a dict to bins
    per_input = getattr(bins, "per_input", (bins,))
    lower, upper = description.input_lower, description.input_upper
    if len(per_input) != len(lower):
        raise ValueError(f"bins: need one set of classes per input ({len(lower)}), got {len(per_input)}")
    for i, each in enumerate(per_input):
        values = [*each.values, *each.thresholds]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            raise ValueError(f"bins: values and thresholds of input {i} must be numbers")
        if not all(math.isfinite(v) and lower[i] <= v <= upper[i] for v in each.values):
            raise ValueError(f"bins: class values of input {i} must lie in [{lower[i]}, {upper[i]}], got {each.values}")
    return bins


def check_against_plant(description: ControllerDescription, plant: PlantModel) -> None:
    """The description fits ``plant``: its bounds, its outputs, M within its horizon N."""
    for name, own in (("input_lower", plant.input_lower), ("input_upper", plant.input_upper)):
        if list(getattr(description, name)) != [float(v) for v in own]:
            raise ControllerRefused(
                f"{name}: must equal {list(own)}, the bounds of plant {plant.name!r}; got {getattr(description, name)}"
            )
    if list(description.output_names) != list(plant.output_names):
        raise ControllerRefused(
            f"output_names: must be {list(plant.output_names)}, the outputs of plant {plant.name!r}; "
            f"got {description.output_names}"
        )
    windows = [("M", description.M)]
    if description.feature_map is not None:
        windows.append(("feature_map.M", description.feature_map.M))
    for name, value in windows:
        if value > plant.horizon:
            raise ControllerRefused(
                f"{name}: must be in 0..{plant.horizon} (the horizon N of plant {plant.name!r}), got {value}"
            )


def expected_features(description: ControllerDescription, plant: PlantModel | None) -> int:
    """How many features the runtime feeds the estimator."""
    feature_map = description.feature_map
    if feature_map is not None and not feature_map.name.startswith("window"):
        assert plant is not None  # a feature map names its plant (checked on parsing)
        return plant.n_x + plant.n_w + 1
    n_y, n_u, M = len(description.output_names), len(description.input_lower), description.M
    clock = description.clock or (feature_map is not None and feature_map.name == "window+clock")
    return (M + 1) * n_y + (M * n_u if description.past_inputs else 0) + int(clock)


def _expected_types(learner: str) -> list[type]:
    if learner == POLICY_LEARNER:
        return [RandomForestRegressor]
    estimator = LEARNERS[learner].factory(0)
    if isinstance(estimator, Pipeline):
        return [Pipeline, *(type(step) for _, step in estimator.steps)]
    return [type(estimator)]


def check_estimator(description: ControllerDescription, estimator, plant: PlantModel | None) -> None:
    """The estimator is the learner's, reads the runtime's features and returns inputs
    (or classes) the description allows; a regressor's leaves lie inside the bounds."""
    found = [type(estimator)] + ([type(s) for _, s in estimator.steps] if isinstance(estimator, Pipeline) else [])
    if found != _expected_types(description.learner):
        names = ", ".join(t.__name__ for t in _expected_types(description.learner))
        raise ControllerRefused(f"model.skops: learner {description.learner!r} is {names}, got {found[0].__name__}")
    features = expected_features(description, plant)
    if getattr(estimator, "n_features_in_", None) != features:
        raise ControllerRefused(
            f"model.skops: n_features_in_ must be {features} (what the feature map makes), "
            f"got {getattr(estimator, 'n_features_in_', None)}"
        )
    n_u = len(description.input_lower)
    if description.target_kind == "classes":
        _check_classes(description, estimator)
    elif is_classifier(estimator):
        raise ControllerRefused("target_kind: 'inputs' for a classifier; must be 'classes'")
    else:
        _check_leaves(estimator, np.asarray(description.input_lower), np.asarray(description.input_upper), n_u)


def _check_classes(description: ControllerDescription, estimator) -> None:
    bins = bins_of(description)
    assert bins is not None  # a classifier's description has bins (checked on parsing)
    classes = np.asarray(getattr(estimator, "classes_", []))
    if not is_classifier(estimator) or classes.size == 0 or not np.isin(classes, bins.classes).all():
        raise ControllerRefused(
            f"model.skops: classes must be among the bins' {bins.classes.tolist()}, got {classes.tolist()[:10]}"
        )


#: How far outside U, as a fraction of U's width, a leaf value may lie: a leaf is the mean of
#: training inputs inside U, and a mean of many inputs on a bound rounds a few ulps past it
#: (0.44900000000000007 for 0.449).  Anything farther is not rounding.
LEAF_ROUNDING = 1e-9


def _check_leaves(forest, lower: np.ndarray, upper: np.ndarray, n_u: int) -> None:
    slack = LEAF_ROUNDING * (upper - lower)
    outputs = getattr(forest, "n_outputs_", None)
    if outputs != n_u:
        raise ControllerRefused(f"model.skops: a regressor of {n_u} inputs must have n_outputs_ = {n_u}, got {outputs}")
    for index, tree in enumerate(forest.estimators_):
        leaves = tree.tree_.children_left == -1
        values = np.asarray(tree.tree_.value)[leaves, :, 0]  # (leaves, n_u)
        if np.any(values < lower - slack) or np.any(values > upper + slack):
            raise ControllerRefused(f"model.skops: tree {index} has leaf inputs outside [{lower}, {upper}]")


class InputOutOfBounds(RuntimeError):
    """What the checks above make impossible: an input outside the bounds, or not finite."""


def checked_input(u: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """``u``, asserted finite and inside [lower, upper] (raises, never clips)."""
    if u.shape != lower.shape or not np.all(np.isfinite(u)) or np.any(u < lower) or np.any(u > upper):
        raise InputOutOfBounds(f"step: input {u.tolist()} outside [{lower.tolist()}, {upper.tolist()}]; not applied")
    return u
