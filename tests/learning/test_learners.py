import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier
from sklearn.metrics import mean_absolute_error
from sklearn.model_selection import GroupShuffleSplit

from learning.learners import ForestPredictor, fit_controller, fit_learner, learner_spec
from plants.labels import PAPER_BINS


def _synthetic(n_groups=30, per_group=20, seed=0):
    rng = np.random.default_rng(seed)
    features = rng.normal(size=(n_groups * per_group, 4))
    u = np.where(features[:, 0] > 0, 0.449, 0.049)
    groups = np.repeat(np.arange(n_groups), per_group)
    return features, u, groups


def test_classifier_learns_a_separable_rule_and_applies_class_values():
    features, u, groups = _synthetic()
    controller = fit_controller(
        features, PAPER_BINS.classify(u), groups, M=3, input_lower=(0.049,), input_upper=(0.449,), bins=PAPER_BINS
    )
    scores = {s.split: s for s in controller.scores}
    assert set(scores) == {"by_sample", "by_scenario"}
    assert scores["by_scenario"].test_score > 0.9
    assert scores["by_sample"].test_confusion.shape == (3, 3)
    applied = controller(features[:50])
    assert applied.shape == (50, 1)
    assert set(np.unique(applied)) <= {0.049, 0.11, 0.449}
    assert np.mean(applied[:, 0] == u[:50]) > 0.9


def test_regressor_predicts_raw_inputs_learns_the_rule_and_clips_to_the_bounds():
    features, u, groups = _synthetic()
    controller = fit_controller(
        features, u[:, None], groups, M=3, input_lower=(0.049,), input_upper=(0.449,), learner="rf_regressor"
    )
    # The same estimator as the plain sklearn recipe of the learner on float64 rows.
    plain = learner_spec("rf_regressor").factory(0).fit(features, u)
    fresh = np.random.default_rng(5).normal(size=(400, 4))
    np.testing.assert_array_equal(controller(fresh)[:, 0], np.clip(plain.predict(fresh), 0.049, 0.449))
    # It learned the rule on windows it never saw (predicting the mean would miss by ~0.2).
    rule = np.where(fresh[:, 0] > 0, 0.449, 0.049)
    assert np.mean(np.abs(controller(fresh)[:, 0] - rule)) < 0.05
    # The by-scenario score is the mean absolute error of an independent split and fit.
    train, test = next(GroupShuffleSplit(n_splits=1, test_size=0.33, random_state=0).split(features, u, groups))
    held_out = learner_spec("rf_regressor").factory(0).fit(features[train], u[train])
    by_scenario = {s.split: s for s in controller.scores}["by_scenario"]
    assert by_scenario.metric == "mean_absolute_error"
    assert by_scenario.test_score == pytest.approx(
        mean_absolute_error(u[test], held_out.predict(features[test])), rel=1e-12
    )
    # Inputs beyond the bounds are clipped to them, exactly.
    narrow = fit_controller(
        features,
        u[:, None],
        groups,
        M=3,
        input_lower=(0.1,),
        input_upper=(0.3,),
        learner="rf_regressor",
        evaluate_splits=False,
    )
    raw = plain.predict(fresh)
    assert np.any(raw > 0.3) and np.any(raw < 0.1)
    np.testing.assert_array_equal(narrow(fresh)[:, 0], np.clip(raw, 0.1, 0.3))


def test_unknown_learner_and_bad_split_are_rejected():
    features, u, groups = _synthetic(4, 5)
    with pytest.raises(ValueError, match="learner: must be one of"):
        fit_controller(features, u, groups, M=0, input_lower=(0,), input_upper=(1,), learner="svm")
    with pytest.raises(ValueError, match=r"test_size: must be in \(0, 1\)"):
        fit_controller(features, u, groups, M=0, input_lower=(0,), input_upper=(1,), bins=PAPER_BINS, test_size=1.5)


def _forest_data(seed=0, n=3000):
    rng = np.random.default_rng(seed)
    features = rng.normal(size=(n, 5)).cumsum(axis=1)
    u = np.select([features[:, 0] > 0.5, features[:, 2] > 0], [0.449, 0.11], 0.049)
    return features, u


@pytest.mark.parametrize("learner", ["rf_classifier", "rf_regressor"])
def test_forest_predictor_is_bit_identical_to_sklearn(learner):
    features, u = _forest_data()
    targets = PAPER_BINS.classify(u) if learner == "rf_classifier" else u
    forest, _ = fit_learner(learner, 4, features[:2000], targets[:2000])
    fresh = np.random.default_rng(9).normal(size=(700, 5)).cumsum(axis=1)
    for x in (features[2000:], fresh, fresh[:1], fresh.astype(np.float32)):
        np.testing.assert_array_equal(ForestPredictor(forest).predict(x), forest.predict(x))
    if learner == "rf_classifier":
        proba_argmax = forest.classes_[np.argmax(forest.predict_proba(fresh), axis=1)]
        np.testing.assert_array_equal(ForestPredictor(forest).predict(fresh), proba_argmax)


def test_forest_predictor_leaves_non_finite_windows_to_sklearn():
    features, u = _forest_data(1, 500)
    forest, _ = fit_learner("rf_classifier", 0, features, PAPER_BINS.classify(u))
    bad = features[:3].copy()
    bad[1, 2] = np.nan
    np.testing.assert_array_equal(ForestPredictor(forest).predict(bad), forest.predict(bad))


def test_forest_fits_do_not_depend_on_threads_and_predict_in_one_order():
    features, u = _forest_data(2, 2000)
    labels = PAPER_BINS.classify(u)
    one, _ = fit_learner("rf_classifier", 5, features, labels, n_jobs=1)
    two, oob = fit_learner("rf_classifier", 5, features, labels, n_jobs=2, out_of_bag=True)
    assert one.n_jobs == two.n_jobs == 1  # predictions sum the trees in one fixed order
    for a, b in zip(one.estimators_, two.estimators_, strict=True):
        for name in ("feature", "threshold", "children_left", "children_right", "value"):
            np.testing.assert_array_equal(getattr(a.tree_, name), getattr(b.tree_, name))
    # The same forest as the plain sklearn recipe on float64 rows.
    plain = RandomForestClassifier(max_leaf_nodes=500, random_state=5, n_jobs=1).fit(features, labels)
    np.testing.assert_array_equal(plain.predict_proba(features), two.predict_proba(features))
    # The out-of-bag predictions are sklearn's, and leave the estimator a plain fit.
    reference = RandomForestClassifier(max_leaf_nodes=500, random_state=5, oob_score=True).fit(features, labels)
    np.testing.assert_array_equal(oob, reference.classes_[np.argmax(reference.oob_decision_function_, axis=1)])
    assert sorted(vars(two)) == sorted(vars(plain)) and two.get_params() == plain.get_params()


def test_fit_controller_scores_do_not_depend_on_threads():
    features, u, groups = _synthetic()
    labels = PAPER_BINS.classify(u)
    runs = [
        fit_controller(
            features,
            labels,
            groups,
            M=3,
            input_lower=(0.049,),
            input_upper=(0.449,),
            bins=PAPER_BINS,
            seed=2,
            n_jobs=n_jobs,
        )
        for n_jobs in (1, 2)
    ]
    for a, b in zip(runs[0].scores, runs[1].scores, strict=True):
        assert (a.split, a.train_score, a.test_score) == (b.split, b.train_score, b.test_score)
        np.testing.assert_array_equal(a.test_confusion, b.test_confusion)


def test_held_out_scores_score_the_controller_itself_without_other_fits():
    features, u, groups = _synthetic(seed=3)
    labels = PAPER_BINS.classify(u)
    held_x, held_u, _ = _synthetic(n_groups=10, seed=4)
    kwargs = dict(M=3, input_lower=(0.049,), input_upper=(0.449,), bins=PAPER_BINS, seed=1)
    held_out = fit_controller(features, labels, groups, validation=(held_x, PAPER_BINS.classify(held_u)), **kwargs)
    splits = fit_controller(features, labels, groups, **kwargs)
    # The controller is the same; only its scores are made differently.
    np.testing.assert_array_equal(held_out.estimator.predict_proba(held_x), splits.estimator.predict_proba(held_x))
    scores = {s.split: s for s in held_out.scores}
    assert {s.estimate for s in splits.scores} == {"33 % split"}
    assert scores["by_scenario"].estimate == "validation campaign"
    assert scores["by_sample"].estimate == "out of bag"
    expected = np.mean(held_out(held_x)[:, 0] == held_u)
    assert scores["by_scenario"].test_score == pytest.approx(expected)
    assert scores["by_scenario"].test_confusion.sum() == len(held_x)
    assert scores["by_sample"].test_confusion.sum() == len(features)
    assert scores["by_scenario"].test_score > 0.9 and scores["by_sample"].test_score > 0.9
    with pytest.raises(ValueError, match="validation: need"):
        fit_controller(features, labels, groups, validation=(held_x[:, :2], held_u), **kwargs)


def test_forest_threads_follow_omp_num_threads(monkeypatch):
    from learning.learners import forest_threads

    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # as in a Dask worker process
    assert forest_threads() == 1
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert forest_threads() >= 1


@pytest.mark.parametrize("learner", ["gradient_boosting", "mlp_classifier"])
def test_the_other_classifiers_learn_a_separable_law_and_round_trip_through_export(learner, tmp_path):
    from learning.export import export_controller, load_controller

    features, u = _forest_data(3, 3000)
    labels = PAPER_BINS.classify(u)
    controller = fit_controller(
        features[:2000],
        labels[:2000],
        np.arange(2000) // 20,
        M=4,
        input_lower=(0.049,),
        input_upper=(0.449,),
        learner=learner,
        bins=PAPER_BINS,
        seed=1,
    )
    accuracy = np.mean(controller.predict(features[2000:]) == labels[2000:])
    assert accuracy > 0.9, accuracy  # the law is two thresholds on the features
    export_controller(controller, tmp_path / learner, output_names=["y"], dt=0.1)
    np.testing.assert_array_equal(load_controller(tmp_path / learner)(features[2000:]), controller(features[2000:]))


def test_a_policy_design_keeps_only_the_map_restarts_a_plants_horizon_reaches():
    from learning.learners import PolicyDesign

    design = PolicyDesign()
    assert design.kalman.anchor_steps == (15, 20, 30, 40, 60, 80, 160)
    assert design.fitted_to(250) is design  # the reactor: every restart runs
    short = design.fitted_to(60)
    assert short.kalman.anchor_steps == (15, 20, 30, 40) and short.trees == design.trees
    assert short.feature_map.kalman.anchor_steps == (15, 20, 30, 40)
    assert design.fitted_to(20).kalman.anchor_steps == (15,)  # k runs 0..19: step 20 is never reached
    assert design.fitted_to(15).kalman.anchor_steps == ()
    with pytest.raises(ValueError, match="horizon: must be >= 1"):
        design.fitted_to(0)


def test_a_policy_design_with_classes_snaps_each_input_to_the_plants_classes():
    from learning.learners import PolicyDesign, fit_policy
    from plants.labels import InputBins, PerInputBins

    rng = np.random.default_rng(0)
    features = rng.uniform(0, 1, size=(200, 3))
    inputs = np.column_stack([5 + 95 * features[:, 0], -8.5 * features[:, 1]])
    bins = PerInputBins((InputBins((52.5,), (5.0, 100.0)), InputBins((-4.25,), (-8.5, 0.0))))
    bounds = {"input_lower": (5.0, -8.5), "input_upper": (100.0, 0.0)}
    design = PolicyDesign(trees=5, leaves=20)
    regressing = fit_policy(features, inputs, design=design, model_name="cstr", bins=bins, **bounds)
    snapping = fit_policy(
        features, inputs, design=PolicyDesign(trees=5, leaves=20, classes=True), model_name="cstr", bins=bins, **bounds
    )
    regressed, snapped = regressing(features), snapping(features)
    assert regressing.bins is None and len(np.unique(regressed[:, 0])) > 2
    assert set(np.unique(snapped[:, 0])) <= {5.0, 100.0} and set(np.unique(snapped[:, 1])) <= {-8.5, 0.0}
    np.testing.assert_array_equal(snapped, bins.inputs(bins.label(regressed)))  # the same forest, snapped
    assert PolicyDesign(classes=True).describe()["classes"] is True and "classes" not in design.describe()
    with pytest.raises(ValueError, match="classes: plant 'cstr' declares no input classes"):
        fit_policy(features, inputs, design=PolicyDesign(classes=True), model_name="cstr", **bounds)


def test_the_deployable_restarts_trust_exact_outputs_to_the_design_and_noisy_ones_to_their_noise():
    from learning.learners import DEPLOYABLE_KALMAN, deployable_anchor_sigma

    assert deployable_anchor_sigma(0.0) == DEPLOYABLE_KALMAN.anchor_sigma_y == 3e-4
    assert deployable_anchor_sigma(0.005) == 0.005
    with pytest.raises(ValueError, match=r"output_noise: must be finite and >= 0"):
        deployable_anchor_sigma(-1.0)
