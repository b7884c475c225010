import numpy as np
import pytest

from control.labels import PAPER_BINS
from control.learning import fit_controller


def _synthetic(n_groups=30, per_group=20, seed=0):
    rng = np.random.default_rng(seed)
    features = rng.normal(size=(n_groups * per_group, 4))
    u = np.where(features[:, 0] > 0, 0.449, 0.049)
    groups = np.repeat(np.arange(n_groups), per_group)
    return features, u, groups


def test_classifier_learns_a_separable_rule_and_applies_class_values():
    features, u, groups = _synthetic()
    controller = fit_controller(features, PAPER_BINS.classify(u), groups, M=3, input_lower=(0.049,),
                                input_upper=(0.449,), bins=PAPER_BINS)
    scores = {s.split: s for s in controller.scores}
    assert set(scores) == {"by_sample", "by_scenario"}
    assert scores["by_scenario"].test_score > 0.9
    assert scores["by_sample"].test_confusion.shape == (3, 3)
    applied = controller(features[:50])
    assert applied.shape == (50, 1)
    assert set(np.unique(applied)) <= {0.049, 0.11, 0.449}
    assert np.mean(applied[:, 0] == u[:50]) > 0.9


def test_regressor_predicts_raw_inputs_within_bounds():
    features, u, groups = _synthetic()
    controller = fit_controller(features, u[:, None], groups, M=3, input_lower=(0.049,),
                                input_upper=(0.449,), learner="rf_regressor")
    applied = controller(features[:20])
    assert np.all((applied >= 0.049) & (applied <= 0.449))
    assert controller.scores[1].metric == "mean_absolute_error"


def test_unknown_learner_and_bad_split_are_rejected():
    features, u, groups = _synthetic(4, 5)
    with pytest.raises(ValueError, match="learner: must be one of"):
        fit_controller(features, u, groups, M=0, input_lower=(0,), input_upper=(1,), learner="svm")
    with pytest.raises(ValueError, match=r"test_size: must be in \(0, 1\)"):
        fit_controller(features, u, groups, M=0, input_lower=(0,), input_upper=(1,),
                       bins=PAPER_BINS, test_size=1.5)
