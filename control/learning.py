"""Learners of the output feedback u = ML(window), behind one interface.

The default is exactly the paper's: ``RandomForestClassifier(max_leaf_nodes=500)``
on the 3-class labels, evaluated on a 33 % test split with confusion matrices.  The
split is reported both by sample (as the paper: overlapping windows of one
trajectory land on both sides, which flatters the test score) and by scenario
(whole trajectories held out, no leakage).  The controller that is returned is
refitted on all samples.

Speed without changing a result: a forest's trees are grown on all the cores this
process may use (each tree's seed is drawn before the trees are dealt out, so the trees
do not depend on ``n_jobs``), and predictions go through :class:`ForestPredictor`,
sklearn's own tree traversal without its per-tree Python overhead, summed over the
trees in sklearn's order, so the predictions are bit-identical to ``predict``.
"""

from __future__ import annotations

import os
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


FORESTS = (RandomForestClassifier, RandomForestRegressor)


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

    _predict: Callable | None = field(default=None, init=False, repr=False, compare=False)

    def predict(self, features: np.ndarray) -> np.ndarray:
        """The estimator's ``predict``, bit for bit, faster for forests (``ForestPredictor``)."""
        if self._predict is None:
            self._predict = predictor(self.estimator)
        return self._predict(np.asarray(features, dtype=float))

    def __call__(self, windows: np.ndarray) -> np.ndarray:
        prediction = self.predict(np.asarray(windows, dtype=float))
        if self.target_kind == "classes":
            u = self.bins.input_of(prediction)[:, None]
        else:
            u = np.asarray(prediction, dtype=float).reshape(len(windows), -1)
        return np.clip(u, self.input_lower, self.input_upper)


class ForestPredictor:
    """``predict`` of a fitted sklearn random forest (one output), bit-identical, fast.

    sklearn's forest predicts tree by tree through joblib, with input validation and a
    config context per tree: about a millisecond of Python per tree, which a closed
    loop of N steps on a batch of 100 windows pays N times 100.  Here each tree's
    Cython ``apply`` finds the leaves, the leaf values are gathered from the tree's
    own ``value`` array and summed over the trees in their order, then divided by the
    number of trees and (classifiers) arg-maxed: the operations of
    ``ForestClassifier.predict_proba`` / ``ForestRegressor.predict`` with
    ``n_jobs=1``, in the same order, so the result is the same to the last bit.
    Windows that sklearn would treat specially (non-finite values, a wrong number of
    features) go to the estimator itself.
    """

    def __init__(self, forest) -> None:
        if not isinstance(forest, FORESTS) or forest.n_outputs_ != 1:
            raise ValueError("forest: need a fitted single-output RandomForestClassifier or RandomForestRegressor")
        self.forest = forest
        self.classifier = isinstance(forest, RandomForestClassifier)
        self.trees = [tree.tree_ for tree in forest.estimators_]
        if self.classifier:
            width = int(forest.n_classes_)
            self.values = [np.ascontiguousarray(tree.value[:, 0, :width]) for tree in self.trees]
        else:
            self.values = [np.ascontiguousarray(tree.value[:, 0, 0]) for tree in self.trees]

    def _float32(self, features) -> np.ndarray | None:
        x = np.asarray(features)
        if x.ndim != 2 or x.shape[1] != self.forest.n_features_in_:
            return None
        x = np.ascontiguousarray(x, dtype=np.float32)  # sklearn's trees compare in float32
        return x if np.isfinite(x).all() else None

    def predict(self, features) -> np.ndarray:
        x = self._float32(features)
        if x is None:
            return self.forest.predict(np.asarray(features, dtype=float))
        total = np.zeros((x.shape[0], *self.values[0].shape[1:]), dtype=np.float64)
        for tree, value in zip(self.trees, self.values):
            total += value[tree.apply(x)]
        total /= len(self.trees)
        if self.classifier:
            return self.forest.classes_.take(np.argmax(total, axis=1), axis=0)
        return total


def predictor(estimator) -> Callable[[np.ndarray], np.ndarray]:
    """``estimator.predict``, through :class:`ForestPredictor` where it applies."""
    if isinstance(estimator, FORESTS) and estimator.n_outputs_ == 1:
        return ForestPredictor(estimator).predict
    return estimator.predict


def _score(predict, kind, labels, x_train, y_train, x_test, y_test, split) -> SplitScore:
    train_prediction, test_prediction = predict(x_train), predict(x_test)
    if kind == "classes":
        return SplitScore(
            split=split,
            train_score=float(accuracy_score(y_train, train_prediction)),
            test_score=float(accuracy_score(y_test, test_prediction)),
            metric="accuracy",
            train_confusion=confusion_matrix(y_train, train_prediction, labels=labels),
            test_confusion=confusion_matrix(y_test, test_prediction, labels=labels),
        )
    return SplitScore(
        split=split,
        train_score=float(mean_absolute_error(y_train, train_prediction)),
        test_score=float(mean_absolute_error(y_test, test_prediction)),
        metric="mean_absolute_error",
    )


def available_cores() -> int:
    """Cores this process may run on (not the host's count, which a container hides)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def fit_learner(learner: str, seed: int, x: np.ndarray, y: np.ndarray, *, n_jobs: int | None = None):
    """``learner_spec(learner).factory(seed).fit(x, y)``, the same estimator, sooner.

    A forest grows its trees on ``n_jobs`` threads (default: every available core)
    from float32 columns (what sklearn's trees compare in anyway; a column per feature
    keeps the splitter's reads local), then gets ``n_jobs=1`` back so that its
    predictions sum the trees in one fixed order.  Neither changes a tree.
    """
    estimator = learner_spec(learner).factory(seed)
    if not isinstance(estimator, FORESTS):
        return estimator.fit(x, y)
    estimator.set_params(n_jobs=available_cores() if n_jobs is None else int(n_jobs))
    estimator.fit(np.asfortranarray(x, dtype=np.float32), y)
    return estimator.set_params(n_jobs=1)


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
    n_jobs: int | None = None,
) -> FittedController:
    """Fit ``learner``; score it on a split by sample and one by scenario (``groups``).

    ``n_jobs``: threads per forest fit (default: every available core); the result
    does not depend on it.
    """
    kind = learner_target_kind(learner)
    if not 0.0 < test_size < 1.0:
        raise ValueError(f"test_size: must be in (0, 1), got {test_size}")
    if kind == "classes" and bins is None:
        raise ValueError("bins: a classifier needs the InputBins that define its classes")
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
            estimator = fit_learner(learner, seed, x[train], y[train], n_jobs=n_jobs)
            scores.append(_score(predictor(estimator), kind, labels, x[train], y[train], x[test], y[test], name))
    return FittedController(
        estimator=fit_learner(learner, seed, x, y, n_jobs=n_jobs),
        learner=learner,
        target_kind=kind,
        M=int(M),
        bins=bins if kind == "classes" else None,
        input_lower=np.asarray(input_lower, dtype=float),
        input_upper=np.asarray(input_upper, dtype=float),
        scores=scores,
        past_inputs=learner_spec(learner).past_inputs,
    )
