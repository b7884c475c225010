"""Learners of the output feedback u = ML(window), behind one interface.

The default is exactly the paper's: ``RandomForestClassifier(max_leaf_nodes=500)``
on the 3-class labels, with test scores and confusion matrices.  They are reported
both by sample (as the paper: overlapping windows of one trajectory land on both
sides, which flatters the test score) and by scenario (whole trajectories held out,
no leakage).  :func:`fit_controller` makes them either as the paper (33 % test
splits, each fitting its own estimator; the controller is refitted on all samples)
or, given held-out scenarios, from the controller itself (out of bag by sample, on
the held-out scenarios by scenario), which costs no other fit.

Speed without changing a result: a forest's trees are grown on the cores this process
may use (each tree's seed is drawn before the trees are dealt out, so the trees do not
depend on ``n_jobs``), and predictions go through :class:`ForestPredictor`,
sklearn's own tree traversal without its per-tree Python overhead, summed over the
trees in sklearn's order, so the predictions are bit-identical to ``predict``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol

import numpy as np
from sklearn.ensemble import (
    HistGradientBoostingClassifier,
    RandomForestClassifier,
    RandomForestRegressor,
)
from sklearn.metrics import accuracy_score, confusion_matrix, mean_absolute_error
from sklearn.model_selection import GroupShuffleSplit, train_test_split
from sklearn.neural_network import MLPClassifier
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from closed_loop.estimation import KalmanSettings
from closed_loop.features import FeatureMap
from plants.labels import Bins

FORESTS = (RandomForestClassifier, RandomForestRegressor)


class Estimator(Protocol):
    """What the learners are: sklearn estimators (which ship no type information)."""

    def fit(self, x: np.ndarray, y: np.ndarray) -> Any: ...

    def predict(self, x: np.ndarray) -> np.ndarray: ...


def _forest_classifier(seed):
    return RandomForestClassifier(max_leaf_nodes=500, random_state=seed, n_jobs=1)


@dataclass(frozen=True)
class LearnerSpec:
    factory: Callable[[int], Estimator]  # seed -> unfitted estimator
    target_kind: Literal["classes", "inputs"]
    past_inputs: bool = False  # features: output window, then the M previous inputs


LEARNERS = {
    "rf_classifier": LearnerSpec(_forest_classifier, "classes"),
    "rf_regressor": LearnerSpec(
        lambda seed: RandomForestRegressor(max_leaf_nodes=500, random_state=seed, n_jobs=1), "inputs"
    ),
    "gradient_boosting": LearnerSpec(lambda seed: HistGradientBoostingClassifier(random_state=seed), "classes"),
    # A small neural network on standardized windows (the outputs' scales differ).
    "mlp_classifier": LearnerSpec(
        lambda seed: make_pipeline(
            StandardScaler(),
            MLPClassifier(hidden_layer_sizes=(64, 64), early_stopping=True, max_iter=200, random_state=seed),
        ),
        "classes",
    ),
    # Beyond the paper: the same forest also sees the inputs it applied.
    "rf_classifier_past_inputs": LearnerSpec(_forest_classifier, "classes", past_inputs=True),
}


#: Mixed into the seed of :func:`scenarios_within_budget`'s priorities, so they are not the
#: stream of any other use of the same seed.
SUBSAMPLE_STREAM = 24


def scenarios_within_budget(
    scenario_ids: np.ndarray, samples_per_scenario: np.ndarray, max_samples: int, seed: int
) -> np.ndarray:
    """The scenarios a fit keeps when their samples exceed ``max_samples``, in ``scenario_ids``' order.

    The rule: every scenario ``i`` has the priority ``p_i``, the ``i``-th draw of
    ``default_rng(SeedSequence([seed, SUBSAMPLE_STREAM])).random``; scenarios are taken
    whole (a split by scenario stays one), lowest priority first, while their samples
    fit.  A scenario's priority depends on ``seed`` and its id only, so the choice is the
    same whatever the order, the chunking or the other scenarios of the store: a pure
    function of (seed, scenario id), and an unbiased sample of the scenarios.  All
    scenarios are kept when they fit.
    """
    ids = np.asarray(scenario_ids, dtype=np.int64)
    counts = np.broadcast_to(np.asarray(samples_per_scenario, dtype=np.int64), ids.shape)
    if isinstance(max_samples, bool) or not isinstance(max_samples, int | np.integer) or max_samples < 1:
        raise ValueError(f"max_samples: must be an integer >= 1, got {max_samples!r}")
    if ids.size and ids.min() < 0:
        raise ValueError(f"scenario_ids: must be >= 0, got {int(ids.min())}")
    if int(counts.sum()) <= max_samples:
        return ids
    priority = np.random.default_rng(np.random.SeedSequence([seed, SUBSAMPLE_STREAM])).random(int(ids.max()) + 1)
    order = np.argsort(priority[ids], kind="stable")
    fits = np.cumsum(counts[order]) <= max_samples
    return ids[np.sort(order[fits])]


def learner_spec(learner: str) -> LearnerSpec:
    try:
        return LEARNERS[learner]
    except KeyError:
        raise ValueError(f"learner: must be one of {sorted(LEARNERS)}, got {learner!r}") from None


def learner_target_kind(learner: str) -> str:
    return learner_spec(learner).target_kind


@dataclass
class SplitScore:
    """Scores of one train/test split; confusion matrices only for classifiers.

    ``estimate``: how the test side was held out: ``33 % split`` (a separate estimator
    fitted on the other 67 %), ``out of bag`` or ``validation campaign`` (the
    controller itself, see :func:`fit_controller`).
    """

    split: str
    train_score: float
    test_score: float
    metric: str
    estimate: str = "33 % split"
    train_confusion: np.ndarray | None = None
    test_confusion: np.ndarray | None = None


@dataclass
class FittedController:
    """A fitted feedback: features (B, (M+1) n_y [+ M n_u with past_inputs]) -> inputs (B, n_u).

    ``feature_map``: None for the paper's window (with ``past_inputs``), else the
    :class:`~closed_loop.features.FeatureMap` whose features the estimator reads (an
    estimator's settings included), and ``model_name`` the plant it runs on."""

    estimator: object
    learner: str
    target_kind: str
    M: int
    bins: Bins | None
    input_lower: np.ndarray
    input_upper: np.ndarray
    scores: list[SplitScore] = field(default_factory=list)
    past_inputs: bool = False
    feature_map: FeatureMap | None = None
    model_name: str | None = None

    _predict: Callable | None = field(default=None, init=False, repr=False, compare=False)

    def predict(self, features: np.ndarray) -> np.ndarray:
        """The estimator's ``predict``, bit for bit, faster for forests (``ForestPredictor``)."""
        if self._predict is None:
            self._predict = predictor(self.estimator)
        return self._predict(np.asarray(features, dtype=float))

    def with_filter(self, kalman: KalmanSettings) -> FittedController:
        """The same policy read through another filter (other MAP restarts, another MAP σ): a
        forest of (x, w, k) does not depend on the estimator that feeds it."""
        if self.feature_map is None:
            raise ValueError("feature_map: a window controller has no filter to change")
        return replace(self, feature_map=replace(self.feature_map, kalman=kalman))

    def __call__(self, windows: np.ndarray) -> np.ndarray:
        prediction = self.predict(np.asarray(windows, dtype=float))
        if self.target_kind != "classes":
            u = np.asarray(prediction, dtype=float).reshape(len(windows), -1)
            if self.bins is not None:  # a regressor of u snapped to the plant's classes (PolicyDesign.classes)
                finite = np.isfinite(u).all(axis=1, keepdims=True)  # a non-finite u stays so: the runtime refuses it
                u = np.where(finite, self.bins.inputs(self.bins.label(np.where(finite, u, 0.0))), u)
        elif self.bins is None:
            raise ValueError("bins: a classifier's controller needs the InputBins that define its classes")
        else:
            u = self.bins.inputs(prediction)
        return np.clip(u, self.input_lower, self.input_upper)


class ForestPredictor:
    """``predict`` of a fitted sklearn random forest (a classifier with one output, or a
    regressor of one or several inputs), bit-identical, fast.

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
        if not _forest_it_predicts(forest):
            raise ValueError("forest: need a fitted single-output RandomForestClassifier or a RandomForestRegressor")
        self.forest = forest
        self.classifier = isinstance(forest, RandomForestClassifier)
        self.trees = [tree.tree_ for tree in forest.estimators_]
        if self.classifier:
            width = int(forest.n_classes_)
            self.values = [np.ascontiguousarray(tree.value[:, 0, :width]) for tree in self.trees]
        elif forest.n_outputs_ == 1:
            self.values = [np.ascontiguousarray(tree.value[:, 0, 0]) for tree in self.trees]
        else:  # several inputs regressed at once: (nodes, n_outputs), as sklearn's tree.predict
            self.values = [np.ascontiguousarray(tree.value[:, :, 0]) for tree in self.trees]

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
        for tree, value in zip(self.trees, self.values, strict=True):
            total += value[tree.apply(x)]
        total /= len(self.trees)
        if self.classifier:
            return self.forest.classes_.take(np.argmax(total, axis=1), axis=0)
        return total


def _forest_it_predicts(estimator) -> bool:
    # A multi-output classifier's predict is per output; only its single-output one is here.
    if isinstance(estimator, RandomForestClassifier):
        return estimator.n_outputs_ == 1
    return isinstance(estimator, RandomForestRegressor)


def predictor(estimator) -> Callable[[np.ndarray], np.ndarray]:
    """``estimator.predict``, through :class:`ForestPredictor` where it applies."""
    if _forest_it_predicts(estimator):
        return ForestPredictor(estimator).predict
    return estimator.predict


def _score(predict, kind, labels, x_train, y_train, x_test, y_test, split) -> SplitScore:
    return _score_predictions(kind, labels, y_train, predict(x_train), y_test, predict(x_test), split, "33 % split")


def _score_predictions(kind, labels, y_train, train_prediction, y_test, test_prediction, split, estimate) -> SplitScore:
    if kind == "classes":
        return SplitScore(
            split=split,
            estimate=estimate,
            train_score=float(accuracy_score(y_train, train_prediction)),
            test_score=float(accuracy_score(y_test, test_prediction)),
            metric="accuracy",
            train_confusion=confusion_matrix(y_train, train_prediction, labels=labels),
            test_confusion=confusion_matrix(y_test, test_prediction, labels=labels),
        )
    return SplitScore(
        split=split,
        estimate=estimate,
        train_score=float(mean_absolute_error(y_train, train_prediction)),
        test_score=float(mean_absolute_error(y_test, test_prediction)),
        metric="mean_absolute_error",
    )


def forest_threads() -> int:
    """Threads a forest fit uses by default: ``OMP_NUM_THREADS`` where it is set (Dask
    sets 1 in its worker processes, whose siblings already fill the cores), else every
    core this process may run on (not the host's count, which a container hides)."""
    configured = os.environ.get("OMP_NUM_THREADS", "").strip()
    if configured.isdigit() and int(configured) > 0:
        return int(configured)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def fit_learner(
    learner: str, seed: int, x: np.ndarray, y: np.ndarray, *, n_jobs: int | None = None, out_of_bag: bool = False
):
    """``learner_spec(learner).factory(seed).fit(x, y)``, the same estimator, sooner.

    A forest grows its trees on ``n_jobs`` threads (default: :func:`forest_threads`),
    then gets ``n_jobs=1`` back so that its predictions sum the trees in one fixed
    order; the trees do not depend on ``n_jobs``.  Returns ``(estimator,
    out_of_bag_prediction)``: with ``out_of_bag`` a forest also predicts each sample
    from the trees whose bootstrap left it out (sklearn's ``oob_score``, which reads
    the fitted trees and changes none; its attributes are dropped again, so the
    estimator equals a plain fit); otherwise, or for another learner, ``None``.
    """
    estimator = learner_spec(learner).factory(seed)
    if not isinstance(estimator, FORESTS):
        return estimator.fit(x, y), None
    out_of_bag = out_of_bag and estimator.bootstrap
    estimator.set_params(n_jobs=forest_threads() if n_jobs is None else int(n_jobs), oob_score=out_of_bag)
    estimator.fit(x, y)
    prediction = None
    if out_of_bag:
        if isinstance(estimator, RandomForestClassifier):
            prediction = estimator.classes_.take(np.argmax(estimator.oob_decision_function_, axis=1), axis=0)
            del estimator.oob_decision_function_
        else:
            prediction = estimator.oob_prediction_
            del estimator.oob_prediction_
        del estimator.oob_score_
    return estimator.set_params(n_jobs=1, oob_score=False), prediction


def fit_controller(
    features: np.ndarray,
    targets: np.ndarray,
    groups: np.ndarray,
    *,
    M: int,
    input_lower,
    input_upper,
    learner: str = "rf_classifier",
    bins: Bins | None = None,
    seed: int = 0,
    test_size: float = 0.33,
    evaluate_splits: bool = True,
    n_jobs: int | None = None,
    validation: tuple[np.ndarray, np.ndarray] | None = None,
) -> FittedController:
    """Fit ``learner``; score it by scenario and by sample (unless not ``evaluate_splits``).

    Without ``validation`` (the paper's procedure): a 33 % split by sample and one by
    scenario (``groups``), each fitting its own estimator on the other 67 %.  With
    ``validation = (features, targets)`` of scenarios the training set does not hold
    (e.g. the validation campaign's own optimal trajectories), the returned controller
    itself is scored and no other estimator is fitted: ``by_scenario`` on
    ``validation``, ``by_sample`` out of bag (a forest's samples, each predicted by the
    trees that did not draw it: held out by sample, leaking neighbouring windows as the
    paper's split does; a learner without bootstrap falls back to the 33 % sample
    split); the train scores are the controller's on all its samples.

    ``n_jobs``: threads per forest fit (default: :func:`forest_threads`); no result
    depends on it.
    """
    kind = learner_target_kind(learner)
    if not 0.0 < test_size < 1.0:
        raise ValueError(f"test_size: must be in (0, 1), got {test_size}")
    if kind == "classes" and bins is None:
        raise ValueError("bins: a classifier needs the InputBins (PerInputBins) that define its classes")
    x = np.asarray(features, dtype=float)
    y = np.asarray(targets)
    if kind == "inputs" and y.ndim == 2 and y.shape[1] == 1:
        y = y[:, 0]
    labels = bins.classes if kind == "classes" and bins is not None else None
    if evaluate_splits and validation is not None:
        return _fit_scored_on_held_out(
            x,
            y,
            validation,
            M=M,
            input_lower=input_lower,
            input_upper=input_upper,
            learner=learner,
            kind=kind,
            bins=bins,
            labels=labels,
            seed=seed,
            test_size=test_size,
            n_jobs=n_jobs,
        )
    scores = _split_scores(x, y, groups, learner, seed, test_size, n_jobs, labels) if evaluate_splits else []
    return FittedController(
        estimator=fit_learner(learner, seed, x, y, n_jobs=n_jobs)[0],
        learner=learner,
        target_kind=kind,
        M=int(M),
        bins=bins if kind == "classes" else None,
        input_lower=np.asarray(input_lower, dtype=float),
        input_upper=np.asarray(input_upper, dtype=float),
        scores=scores,
        past_inputs=learner_spec(learner).past_inputs,
    )


def _split_scores(x, y, groups, learner: str, seed: int, test_size: float, n_jobs, labels) -> list[SplitScore]:
    """The paper's scores: a ``test_size`` split by sample and one by scenario (``groups``),
    each fitting its own estimator on the rest."""
    kind = learner_target_kind(learner)
    by_sample = train_test_split(np.arange(len(y)), test_size=test_size, random_state=seed)
    splitter = GroupShuffleSplit(n_splits=1, test_size=test_size, random_state=seed)
    by_scenario = next(splitter.split(x, y, groups))
    scores = []
    for name, (train, test) in (("by_sample", by_sample), ("by_scenario", by_scenario)):
        estimator, _ = fit_learner(learner, seed, x[train], y[train], n_jobs=n_jobs)
        scores.append(_score(predictor(estimator), kind, labels, x[train], y[train], x[test], y[test], name))
    return scores


def _fit_scored_on_held_out(
    x, y, validation, *, M, input_lower, input_upper, learner, kind, bins, labels, seed, test_size, n_jobs
) -> FittedController:
    """The controller, scored on ``validation`` (by scenario) and out of bag (by sample)."""
    x_validation = np.asarray(validation[0], dtype=float)
    y_validation = np.asarray(validation[1])
    if kind == "inputs" and y_validation.ndim == 2 and y_validation.shape[1] == 1:
        y_validation = y_validation[:, 0]
    if (
        x_validation.ndim != 2
        or x_validation.shape[1] != x.shape[1]
        or len(x_validation) != len(y_validation)
        or len(x_validation) == 0
    ):
        raise ValueError(
            f"validation: need (features, targets) with {x.shape[1]} features per sample and one "
            f"target each, got shapes {x_validation.shape}, {y_validation.shape}"
        )
    estimator, out_of_bag = fit_learner(learner, seed, x, y, n_jobs=n_jobs, out_of_bag=True)
    predict = predictor(estimator)
    train_prediction = predict(x)
    if out_of_bag is None:  # no bootstrap: the paper's sample split, one more fit
        train, test = train_test_split(np.arange(len(y)), test_size=test_size, random_state=seed)
        split_estimator, _ = fit_learner(learner, seed, x[train], y[train], n_jobs=n_jobs)
        by_sample = _score(predictor(split_estimator), kind, labels, x[train], y[train], x[test], y[test], "by_sample")
    else:
        by_sample = _score_predictions(kind, labels, y, train_prediction, y, out_of_bag, "by_sample", "out of bag")
    by_scenario = _score_predictions(
        kind, labels, y, train_prediction, y_validation, predict(x_validation), "by_scenario", "validation campaign"
    )
    return FittedController(
        estimator=estimator,
        learner=learner,
        target_kind=kind,
        M=int(M),
        bins=bins if kind == "classes" else None,
        input_lower=np.asarray(input_lower, dtype=float),
        input_upper=np.asarray(input_upper, dtype=float),
        scores=[by_sample, by_scenario],
        past_inputs=learner_spec(learner).past_inputs,
    )


# The filter of docs/deployable.md, chosen on the selection cloud: an EKF that trusts its prior
# (sigma_y 0.05) restarted from the full-information MAP estimate at steps 15, 20, 30, 40, 60, 80
# and 160, which trusts exact outputs to 3e-4 (the tail's round, issue 25: the MAP of every output
# so far is found, but the prior pulls the w that the early outputs leave free towards w0; a
# third of the CE NMPC's 1e-3 weakens that pull).  With measurement noise, anchor_sigma_y is the
# sensor's std instead (benchmarks/deployable.py, flows/baselines.py).
DEPLOYABLE_KALMAN = KalmanSettings(sigma_y=0.05, anchor_steps=(15, 20, 30, 40, 60, 80, 160), anchor_sigma_y=3e-4)


#: The C library's forest (learning.native: trees, leaves), chosen on the selection cloud for footprint as well
#: as gap (docs/deployable.md, the policy family): 3 trees of at most 3 000 leaves make a 374 kB
#: library where the Python runtime's 50 x 5 000 make 4.47 MB, 0.1 point behind it in Python.
NATIVE_TREES, NATIVE_LEAVES = 3, 3000


def deployable_anchor_sigma(output_noise: float) -> float:
    """How much the deployable filter's MAP restarts trust the outputs: the design's 3e-4 on
    exact outputs, the sensor's std with noise (a σ below the noise is what loses there,
    docs/deployable.md)."""
    if not (np.isfinite(output_noise) and output_noise >= 0):
        raise ValueError(f"output_noise: must be finite and >= 0, got {output_noise!r}")
    return float(output_noise) if output_noise > 0 else DEPLOYABLE_KALMAN.anchor_sigma_y


@dataclass(frozen=True)
class PolicyDesign:
    """The deployable output feedback: a forest policy of (x, w, k), fitted on the stored
    optimal trajectories (where, by the principle of optimality, u*_k is exactly a
    function of them), run on line on a Kalman filter's estimate of (x, w) from the
    outputs (certainty equivalence; :mod:`closed_loop.features`' ``estimate+clock``).

    ``kalman``: the filter (chosen on a selection cloud, see docs/deployable.md);
    ``trees`` / ``leaves`` / ``min_samples_leaf``: the forest; ``stride``: every
    stride-th step of each training trajectory is a sample.  ``classes``: the regressed
    inputs snapped to the plant's input classes, per input, by its own thresholds (a
    bang-bang plant's inputs are then its class values); off by default, the design
    chosen on the selection cloud regresses."""

    kalman: KalmanSettings = DEPLOYABLE_KALMAN
    trees: int = 50
    leaves: int = 5000
    min_samples_leaf: int = 2
    stride: int = 2
    classes: bool = False

    def __post_init__(self) -> None:
        for name in ("trees", "leaves", "min_samples_leaf", "stride"):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, np.integer))
                or value < (2 if name == "leaves" else 1)
            ):
                raise ValueError(f"{name}: must be an integer >= {2 if name == 'leaves' else 1}, got {value!r}")
        if not isinstance(self.classes, bool):
            raise ValueError(f"classes: must be true or false, got {self.classes!r}")

    @property
    def feature_map(self) -> FeatureMap:
        """What the policy reads on line."""
        return FeatureMap("estimate+clock", M=0, kalman=self.kalman)

    def fitted_to(self, horizon: int) -> PolicyDesign:
        """This design for a plant of ``horizon`` steps: the filter's MAP restarts that the
        loop never reaches (steps >= horizon; the reactor's 80 and 160 on a 60-step plant)
        are dropped, so that the exported controller and its report state the restarts
        that run.  The remaining ones are the reactor's steps, not rescaled: a restart
        schedule is chosen on a selection cloud, which no other plant has had."""
        if horizon < 1:
            raise ValueError(f"horizon: must be >= 1, got {horizon}")
        reached = tuple(step for step in self.kalman.anchor_steps if step < horizon)
        if reached == self.kalman.anchor_steps:
            return self
        return replace(self, kalman=replace(self.kalman, anchor_steps=reached))

    def describe(self) -> dict:
        return {
            "kalman": self.kalman.describe(),
            "trees": self.trees,
            "leaves": self.leaves,
            "min_samples_leaf": self.min_samples_leaf,
            "stride": self.stride,
            **({"classes": True} if self.classes else {}),  # absent when off: earlier designs read the same
        }


def fit_policy(
    features: np.ndarray,
    inputs: np.ndarray,
    *,
    design: PolicyDesign,
    model_name: str,
    input_lower,
    input_upper,
    seed: int = 0,
    n_jobs: int | None = None,
    bins: Bins | None = None,
) -> FittedController:
    """A forest regressor of the inputs (n_samples, n_u) on state+w+clock ``features``,
    returned as the controller that reads ``design.feature_map`` (the estimate) on line;
    with ``design.classes``, its inputs snapped to ``bins`` (the plant's classes)."""
    if design.classes and bins is None:
        raise ValueError(f"classes: plant {model_name!r} declares no input classes (input_bins) to snap to")
    forest = RandomForestRegressor(
        n_estimators=design.trees,
        max_leaf_nodes=design.leaves,
        min_samples_leaf=design.min_samples_leaf,
        random_state=seed,
        n_jobs=n_jobs or forest_threads(),
    )
    inputs = np.asarray(inputs, dtype=float)
    forest.fit(features, inputs[:, 0] if inputs.shape[1] == 1 else inputs)
    forest.set_params(n_jobs=1)  # on line one scenario at a time: no thread pool per step
    return FittedController(
        estimator=forest,
        learner="rf_policy",
        target_kind="inputs",
        M=0,
        bins=bins if design.classes else None,
        input_lower=np.asarray(input_lower, dtype=float),
        input_upper=np.asarray(input_upper, dtype=float),
        feature_map=design.feature_map,
        model_name=model_name,
    )
