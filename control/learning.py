"""Learners of the output feedback u = ML(window), behind one interface.

The default is exactly the paper's: ``RandomForestClassifier(max_leaf_nodes=500)``
on the 3-class labels, evaluated on a 33 % test split with confusion matrices.  The
split is reported both by sample (as the paper: overlapping windows of one
trajectory land on both sides, which flatters the test score) and by scenario
(whole trajectories held out, no leakage).  The controller that is returned is
refitted on all samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from sklearn.ensemble import (
    HistGradientBoostingClassifier,
    RandomForestClassifier,
    RandomForestRegressor,
)
from sklearn.metrics import accuracy_score, confusion_matrix, mean_absolute_error
from sklearn.model_selection import GroupShuffleSplit, train_test_split

from control.labels import InputBins


def _forest_classifier(seed):
    return RandomForestClassifier(max_leaf_nodes=500, random_state=seed, n_jobs=1)


@dataclass(frozen=True)
class LearnerSpec:
    factory: Callable[[int], object]  # seed -> unfitted estimator
    target_kind: str  # "classes" or "inputs"
    past_inputs: bool = False  # features: output window, then the M previous inputs


LEARNERS = {
    "rf_classifier": LearnerSpec(_forest_classifier, "classes"),
    "rf_regressor": LearnerSpec(
        lambda seed: RandomForestRegressor(max_leaf_nodes=500, random_state=seed, n_jobs=1), "inputs"),
    "gradient_boosting": LearnerSpec(lambda seed: HistGradientBoostingClassifier(random_state=seed), "classes"),
    # Beyond the paper: the same forest also sees the inputs it applied.
    "rf_classifier_past_inputs": LearnerSpec(_forest_classifier, "classes", past_inputs=True),
}


def learner_spec(learner: str) -> LearnerSpec:
    try:
        return LEARNERS[learner]
    except KeyError:
        raise ValueError(f"learner: must be one of {sorted(LEARNERS)}, got {learner!r}") from None


def learner_target_kind(learner: str) -> str:
    return learner_spec(learner).target_kind


@dataclass
class SplitScore:
    """Scores of one train/test split; confusion matrices only for classifiers."""

    split: str
    train_score: float
    test_score: float
    metric: str
    train_confusion: np.ndarray | None = None
    test_confusion: np.ndarray | None = None


@dataclass
class FittedController:
    """A fitted feedback: features (B, (M+1) n_y [+ M n_u with past_inputs]) -> inputs (B, n_u)."""

    estimator: object
    learner: str
    target_kind: str
    M: int
    bins: InputBins | None
    input_lower: np.ndarray
    input_upper: np.ndarray
    scores: list[SplitScore] = field(default_factory=list)
    past_inputs: bool = False

    def __call__(self, windows: np.ndarray) -> np.ndarray:
        prediction = self.estimator.predict(np.asarray(windows, dtype=float))
        if self.target_kind == "classes":
            u = self.bins.input_of(prediction)[:, None]
        else:
            u = np.asarray(prediction, dtype=float).reshape(len(windows), -1)
        return np.clip(u, self.input_lower, self.input_upper)


def _score(estimator, kind, labels, x_train, y_train, x_test, y_test, split) -> SplitScore:
    if kind == "classes":
        return SplitScore(
            split=split,
            train_score=float(accuracy_score(y_train, estimator.predict(x_train))),
            test_score=float(accuracy_score(y_test, estimator.predict(x_test))),
            metric="accuracy",
            train_confusion=confusion_matrix(y_train, estimator.predict(x_train), labels=labels),
            test_confusion=confusion_matrix(y_test, estimator.predict(x_test), labels=labels),
        )
    return SplitScore(
        split=split,
        train_score=float(mean_absolute_error(y_train, estimator.predict(x_train))),
        test_score=float(mean_absolute_error(y_test, estimator.predict(x_test))),
        metric="mean_absolute_error",
    )


def fit_controller(
    features: np.ndarray,
    targets: np.ndarray,
    groups: np.ndarray,
    *,
    M: int,
    input_lower,
    input_upper,
    learner: str = "rf_classifier",
    bins: InputBins | None = None,
    seed: int = 0,
    test_size: float = 0.33,
    evaluate_splits: bool = True,
) -> FittedController:
    """Fit ``learner``; score it on a split by sample and one by scenario (``groups``)."""
    kind = learner_target_kind(learner)
    if not 0.0 < test_size < 1.0:
        raise ValueError(f"test_size: must be in (0, 1), got {test_size}")
    if kind == "classes" and bins is None:
        raise ValueError("bins: a classifier needs the InputBins that define its classes")
    factory = learner_spec(learner).factory
    x = np.asarray(features, dtype=float)
    y = np.asarray(targets)
    if kind == "inputs" and y.ndim == 2 and y.shape[1] == 1:
        y = y[:, 0]
    labels = bins.classes if kind == "classes" else None
    scores = []
    if evaluate_splits:
        by_sample = train_test_split(np.arange(len(y)), test_size=test_size, random_state=seed)
        splitter = GroupShuffleSplit(n_splits=1, test_size=test_size, random_state=seed)
        by_scenario = next(splitter.split(x, y, groups))
        for name, (train, test) in (("by_sample", by_sample), ("by_scenario", by_scenario)):
            estimator = factory(seed).fit(x[train], y[train])
            scores.append(_score(estimator, kind, labels, x[train], y[train], x[test], y[test], name))
    return FittedController(
        estimator=factory(seed).fit(x, y),
        learner=learner,
        target_kind=kind,
        M=int(M),
        bins=bins if kind == "classes" else None,
        input_lower=np.asarray(input_lower, dtype=float),
        input_upper=np.asarray(input_upper, dtype=float),
        scores=scores,
        past_inputs=learner_spec(learner).past_inputs,
    )
