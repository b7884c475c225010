import numpy as np
import pytest

from plants.labels import PAPER_BINS, InputBins
from storage.training import derive_training_set
from tests.storage.conftest import tree_digest


def naive_training_set(ds, M, m):
    """One sample at a time, straight from the paper's definition (eq. 14)."""
    features, targets, ids, ks = [], [], [], []
    for i, scenario in enumerate(ds["scenario"].values):
        if ds["status"].values[i] not in (1, 2):
            continue
        y = ds["y"].values[i]
        u = ds["u"].values[i]
        for k in range(M, M + m):
            window = []
            for lag in range(M + 1):
                window.extend(y[k - lag])
            features.append(window)
            targets.append(u[k])
            ids.append(scenario)
            ks.append(k)
    return np.array(features), np.array(targets), np.array(ids), np.array(ks)


@pytest.mark.parametrize("M, m", [(0, 1), (3, 5), (10, 10), (0, 20), (19, 1)])
def test_derivation_equals_a_naive_per_sample_loop(solved_store, M, m):
    ds = solved_store.dataset().load()
    derived = derive_training_set(ds, M, m, targets="inputs")
    features, targets, ids, ks = naive_training_set(ds, M, m)
    np.testing.assert_array_equal(derived.features, features)
    np.testing.assert_array_equal(derived.targets, targets)
    np.testing.assert_array_equal(derived.scenario, ids)
    np.testing.assert_array_equal(derived.k, ks)
    assert derived.features.shape == (len(ids), M + 1)
    assert derived.feature_names[0] == "position[k]"


def test_only_solved_scenarios_are_used(solved_store):
    ds = solved_store.dataset().load()
    ds["status"][3] = 3  # failed
    derived = derive_training_set(ds, 2, 4)
    assert 3 not in derived.scenario and len(derived) == 9 * 4


def test_classes_follow_the_paper_bins():
    u = np.array([0.049, 0.075, 0.0751, 0.14, 0.1401, 0.449])
    np.testing.assert_array_equal(PAPER_BINS.classify(u), [1, 1, 2, 2, 3, 3])
    np.testing.assert_allclose(PAPER_BINS.input_of([1, 2, 3]), [0.049, 0.11, 0.449])
    custom = InputBins(thresholds=(0.0,), values=(-1.0, 1.0))
    np.testing.assert_array_equal(custom.classify([-0.5, 0.0, 0.5]), [1, 1, 2])


def test_class_targets_bin_the_raw_inputs(solved_store):
    ds = solved_store.dataset()
    bins = InputBins(thresholds=(0.0,), values=(-1.0, 1.0))
    classes = derive_training_set(ds, 2, 5, targets="classes", bins=bins)
    raw = derive_training_set(ds, 2, 5, targets="inputs")
    np.testing.assert_array_equal(classes.targets, np.where(raw.targets[:, 0] <= 0, 1, 2))


@pytest.mark.parametrize(
    "M, m, message",
    [
        (-1, 5, r"M: must be an integer >= 0, got -1"),
        (2, 0, r"m: must be an integer >= 1, got 0"),
        (5, 16, r"M \+ m: must be <= N = 20 .* allowed m for this M is 1\.\.15"),
        (20, 1, r"M: must be < N = 20"),
    ],
)
def test_bad_window_lengths_are_rejected_and_the_store_is_unchanged(solved_store, M, m, message):
    before = tree_digest(solved_store.url)
    with pytest.raises(ValueError, match=message):
        derive_training_set(solved_store.dataset(), M, m)
    assert tree_digest(solved_store.url) == before


def test_bad_target_kind_is_rejected(solved_store):
    with pytest.raises(ValueError, match="targets: must be 'classes' or 'inputs'"):
        derive_training_set(solved_store.dataset(), 1, 1, targets="labels")


@pytest.mark.parametrize("M, m", [(0, 3), (3, 5), (6, 14)])
def test_past_input_features_equal_a_naive_loop(solved_store, M, m):
    ds = solved_store.dataset().load()
    derived = derive_training_set(ds, M, m, targets="inputs", past_inputs=True)
    features, _, _, _ = naive_training_set(ds, M, m)
    u = ds["u"].values[np.isin(ds["status"].values, (1, 2))]
    expected_inputs = [
        [u[i, k - lag, 0] for lag in range(1, M + 1)] for i in range(u.shape[0]) for k in range(M, M + m)
    ]
    np.testing.assert_array_equal(derived.features[:, : M + 1], features)
    np.testing.assert_array_equal(derived.features[:, M + 1 :], np.array(expected_inputs).reshape(len(derived), M))
    assert derived.feature_names[M + 1 :] == tuple(f"force[k-{lag}]" for lag in range(1, M + 1))
