"""The certificate's sample sizes against their closed forms, and its coverage by simulation:
a synthetic controller with a known failure rate, certified over many repeated experiments."""

from __future__ import annotations

import math

import numpy as np
import pytest

from closed_loop.certification import (
    allowed_failures,
    bounds_held,
    certify,
    failure_tail,
    risk_bound,
    samples_needed,
    scores,
    smallest_certified_gap,
)


@pytest.mark.parametrize(
    ("epsilon", "delta"), [(0.05, 1e-3), (0.1, 0.05), (0.01, 1e-6), (0.2, 0.01), (0.5, 0.5), (0.001, 0.1)]
)
def test_zero_failures_is_the_closed_form(epsilon, delta):
    assert samples_needed(epsilon, delta) == math.ceil(math.log(delta) / math.log(1 - epsilon))


def test_the_issue_case_needs_135_scenarios():
    assert samples_needed(0.05, 1e-3) == 135
    assert allowed_failures(135, 0.05, 1e-3) == 0
    assert allowed_failures(134, 0.05, 1e-3) == -1


@pytest.mark.parametrize("failures", [1, 2, 5, 20])
def test_with_failures_it_is_the_smallest_n_whose_tail_is_below_delta(failures):
    epsilon, delta = 0.05, 1e-3
    n = samples_needed(epsilon, delta, failures)
    assert failure_tail(n, failures, epsilon) <= delta < failure_tail(n - 1, failures, epsilon)
    assert allowed_failures(n, epsilon, delta) == failures


def test_risk_bound_with_no_failure_is_the_closed_form_and_inverts_the_sample_size():
    for n in (10, 135, 1000):
        assert risk_bound(n, 0, 1e-3) == pytest.approx(1 - 1e-3 ** (1 / n), rel=1e-9)
    n = samples_needed(0.05, 1e-3, 3)
    assert risk_bound(n, 3, 1e-3) <= 0.05 < risk_bound(n - 1, 3, 1e-3)
    assert risk_bound(5, 5, 0.1) == 1.0


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda: samples_needed(0.0, 0.1), "epsilon"),
        (lambda: samples_needed(0.1, 1.0), "delta"),
        (lambda: samples_needed(0.1, 0.1, -1), "failures"),
        (lambda: allowed_failures(0, 0.1, 0.1), "n_scenarios"),
        (lambda: risk_bound(3, 4, 0.1), "failures"),
        (lambda: certify("c", [0.1], epsilon=0.1, delta=0.1, gap=-1.0), "gap"),
    ],
)
def test_bad_input_names_the_field(call, field):
    with pytest.raises(ValueError, match=f"^{field}: "):
        call()


@pytest.mark.parametrize("failures", [0, 3])
def test_a_controller_failing_more_often_than_epsilon_is_certified_in_at_most_delta_of_experiments(failures):
    epsilon, delta, experiments = 0.1, 0.05, 20_000
    n = samples_needed(epsilon, delta, failures)
    k = allowed_failures(n, epsilon, delta)
    rng = np.random.default_rng(0)
    margin = 4 * math.sqrt(delta * (1 - delta) / experiments)
    # p just above ε: the statement "P(fail) <= ε" is then wrong each time it is certified.
    wrong = np.mean(rng.binomial(n, 1.01 * epsilon, size=experiments) <= k)
    assert wrong <= delta + margin
    # The test can fail: a rate above what the data support is certified far more often.
    assert np.mean(rng.binomial(n, 0.5 * epsilon, size=experiments) <= k) > 2 * delta
    assert np.mean(rng.binomial(n, 2.5 * epsilon, size=experiments) <= k) < delta


def test_the_smallest_certified_gap_is_wrong_in_at_most_delta_of_experiments():
    """Gaps ~ Exp(1): the true (1 - ε) quantile is -ln ε; the certified γ is below it (the
    statement P(gap > γ) <= ε false) in at most δ of the experiments."""
    epsilon, delta, experiments = 0.1, 0.05, 20_000
    n = samples_needed(epsilon, delta, 2)
    rng = np.random.default_rng(1)
    gaps = rng.exponential(size=(experiments, n))
    certified = smallest_certified_gap(gaps, epsilon, delta)
    assert certified[0] == smallest_certified_gap(gaps[0], epsilon, delta)
    wrong = np.mean(certified < -math.log(epsilon))
    assert wrong <= delta + 4 * math.sqrt(delta * (1 - delta) / experiments)
    # and the certified γ is not vacuous: below the (1 - ε / 4) quantile most of the time
    assert np.median(certified) < -math.log(epsilon / 4)


def test_scores_and_certificate_count_a_broken_bound_as_a_failure_at_every_gap():
    x = np.zeros((3, 4, 2))
    x[1, 2, 0] = 2.0  # above the state bound
    x[2, 3, 1] = np.nan
    u = np.zeros((3, 3, 1))
    held = bounds_held(x, u, [-1, -1], [1, 1], [-1], [1])
    assert held.tolist() == [True, False, False]
    u[0, 1, 0] = -1.5
    assert not bounds_held(x, u, [-1, -1], [1, 1], [-1], [1])[0]
    score = scores([1.05, 1.0, np.nan], [1.0, 1.0, 1.0], [True, False, True])
    assert score[0] == pytest.approx(0.05) and np.isinf(score[1:]).all()
    certificate = certify("c", score, epsilon=0.5, delta=0.5, gap=1.0)
    assert (certificate.failures, certificate.bound_violations, certificate.n_scenarios) == (2, 2, 3)
    assert certificate.mean_gap == pytest.approx(0.05)


def test_the_certificate_certifies_exactly_when_failures_are_at_most_allowed():
    epsilon, delta = 0.05, 1e-3
    n = samples_needed(epsilon, delta, 1)
    score = np.linspace(0.0, 0.08, n)
    assert certify("c", score, epsilon=epsilon, delta=delta, gap=0.1).certified
    one_failure = score.copy()
    one_failure[0] = 0.2
    passed = certify("c", one_failure, epsilon=epsilon, delta=delta, gap=0.1)
    assert passed.certified and passed.failures == 1
    assert passed.smallest_certified_gap == pytest.approx(score[-1])
    two = one_failure.copy()
    two[1] = np.inf
    refused = certify("c", two, epsilon=epsilon, delta=delta, gap=0.1)
    assert not refused.certified and refused.risk_bound > epsilon
    assert refused.smallest_certified_gap == pytest.approx(0.2)  # one failure allowed: the worst loop left
    two[0] = np.inf
    assert certify("c", two, epsilon=epsilon, delta=delta, gap=0.1).smallest_certified_gap == np.inf
