"""Probabilistic performance certificates of a controller from i.i.d. closed loops.

A closed loop on a scenario drawn from the plant's sampling law *succeeds* when its gap
to J* is at most γ and every state and input bound held along it; otherwise it *fails*.
With p the (unknown) failure probability and F the failures among N fresh scenarios,
F ~ Binomial(N, p).  The certificate is the one-sided binomial test of "p > ε":

    certified  <=>  F <= k_max(N, ε, δ),   k_max = the largest k with P(Bin(N, ε) <= k) <= δ,

so that, whatever p >= ε, the chance of certifying is at most δ: "with confidence 1 − δ,
P(gap <= γ and bounds held) >= 1 − ε".  Its tightest ε for the data is the one-sided
Clopper–Pearson upper bound on p (:func:`risk_bound`).  The number of scenarios that
allows k failures is the smallest N with P(Bin(N, ε) <= k) <= δ (:func:`samples_needed`;
k = 0: N >= ln δ / ln(1 − ε)), as in Karg, Alamo and Lucia's probabilistic validation of
learned controllers.

The inverse question (:func:`smallest_certified_gap`): for given N, ε, δ the smallest γ the
data certify is the (N − k_max)-th smallest per-scenario score (the gap, +inf where a bound
broke): a distribution-free order-statistic bound (Wilks), valid although γ is read off the
same data, because P(P(score > s_(N−k)) > ε) <= P(Bin(N, ε) <= k).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats

from closed_loop.metrics import relative_gaps


def _check_probability(name: str, value: float) -> float:
    if not 0 < value < 1:
        raise ValueError(f"{name}: must be in (0, 1), got {value!r}")
    return float(value)


def _check_count(name: str, value: int, low: int = 0) -> int:
    if int(value) != value or value < low:
        raise ValueError(f"{name}: must be an integer >= {low}, got {value!r}")
    return int(value)


def failure_tail(n: int, failures: int, epsilon: float) -> float:
    """P(Bin(n, ε) <= failures): the chance of so few failures were the failure rate ε."""
    return float(stats.binom.cdf(failures, n, epsilon))


def samples_needed(epsilon: float, delta: float, failures: int = 0) -> int:
    """The fewest scenarios N whose certificate allows ``failures`` failures: the smallest
    N with P(Bin(N, ε) <= failures) <= δ (zero failures: ceil(ln δ / ln(1 − ε)))."""
    epsilon, delta = _check_probability("epsilon", epsilon), _check_probability("delta", delta)
    failures = _check_count("failures", failures)
    n = max(failures + 1, math.ceil(math.log(delta) / math.log1p(-epsilon)))
    while failure_tail(n, failures, epsilon) > delta:
        # The tail falls in N; doubling then bisecting keeps this to a few dozen evaluations.
        n *= 2
    low = max(failures + 1, n // 2)
    while low < n:
        middle = (low + n) // 2
        low, n = (middle + 1, n) if failure_tail(middle, failures, epsilon) > delta else (low, middle)
    return n


def allowed_failures(n: int, epsilon: float, delta: float) -> int:
    """k_max(N, ε, δ): the most failures among n scenarios that still certify risk ε at
    confidence 1 − δ; −1 where n scenarios are too few even with none."""
    n = _check_count("n_scenarios", n, 1)
    epsilon, delta = _check_probability("epsilon", epsilon), _check_probability("delta", delta)
    counts = np.arange(n + 1)
    certifying = counts[stats.binom.cdf(counts, n, epsilon) <= delta]
    return int(certifying[-1]) if certifying.size else -1


def risk_bound(n: int, failures: int, delta: float) -> float:
    """The smallest ε that ``failures`` among ``n`` certify at confidence 1 − δ: the one-sided
    Clopper–Pearson upper bound on the failure rate (1 where every scenario failed)."""
    n = _check_count("n_scenarios", n, 1)
    failures = _check_count("failures", failures)
    if failures > n:
        raise ValueError(f"failures: must be in [0, {n}] (n_scenarios), got {failures}")
    delta = _check_probability("delta", delta)
    return 1.0 if failures == n else float(stats.beta.ppf(1 - delta, failures + 1, n - failures))


def bounds_held(x, u, state_lower, state_upper, input_lower, input_upper) -> np.ndarray:
    """(B,) bool: every state of x (B, N+1, n_x) and input of u (B, N, n_u) finite and
    within its bounds along the whole loop."""
    x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
    states = np.all((x >= state_lower) & (x <= state_upper), axis=(1, 2))
    inputs = np.all((u >= input_lower) & (u <= input_upper), axis=(1, 2))
    return states & inputs


def scores(j, j_star, held) -> np.ndarray:
    """Per-scenario score: the gap to J*, +inf where the loop broke a bound or its cost is
    not finite (such a loop fails at every γ)."""
    j, j_star, held = np.asarray(j, dtype=float), np.asarray(j_star, dtype=float), np.asarray(held, dtype=bool)
    if not j.shape == j_star.shape == held.shape or j.ndim != 1:
        raise ValueError(f"J, J*, bounds: need vectors of one length, got {j.shape}, {j_star.shape}, {held.shape}")
    usable = held & np.isfinite(j)
    score = np.full(j.shape, np.inf)
    if usable.any():
        score[usable] = relative_gaps(j[usable], j_star[usable])
    return score


def smallest_certified_gap(score, epsilon: float, delta: float):
    """The smallest γ these scores certify at risk ε and confidence 1 − δ: the
    (N − k_max)-th smallest score; +inf where N is too few or too many loops broke a bound.
    ``score`` (..., N): one experiment per row, a float for a vector."""
    score = np.sort(np.asarray(score, dtype=float), axis=-1)
    k = allowed_failures(score.shape[-1], epsilon, delta)
    certified = np.full(score.shape[:-1], np.inf) if k < 0 else score[..., score.shape[-1] - 1 - k]
    return float(certified) if certified.ndim == 0 else certified


def statement(epsilon: float, delta: float, gap: float) -> str:
    return (
        f"with confidence 1 - {delta:g}, P(gap <= {gap:g} and bounds held) >= 1 - {epsilon:g} "
        "on a scenario drawn from the plant's sampling law"
    )


@dataclass(frozen=True)
class Certificate:
    """One controller's certificate on its n scenarios."""

    controller: str
    epsilon: float
    delta: float
    gap: float
    n_scenarios: int
    failures: int  # gap > γ or a bound broken
    bound_violations: int
    allowed_failures: int  # k_max(n, ε, δ)
    certified: bool
    risk_bound: float  # the smallest ε these failures certify at 1 − δ
    smallest_certified_gap: float  # the smallest γ the data certify at this ε, δ
    mean_gap: float  # over loops that held their bounds
    max_gap: float
    statement: str

    def as_dict(self) -> dict:
        """The fields, a non-finite number as None (JSON has no infinity: no γ certified)."""
        return {
            name: None if isinstance(value, float) and not math.isfinite(value) else value
            for name, value in asdict(self).items()
        }


def certify(controller: str, score, *, epsilon: float, delta: float, gap: float) -> Certificate:
    """The certificate of ``controller`` from its per-scenario scores (:func:`scores`)."""
    score = np.asarray(score, dtype=float)
    if score.ndim != 1 or score.size == 0:
        raise ValueError(f"score: need a non-empty vector of per-scenario scores, got shape {score.shape}")
    if not gap >= 0:
        raise ValueError(f"gap: must be >= 0, got {gap!r}")
    n = score.size
    failures = int(np.sum(score > gap))
    k = allowed_failures(n, epsilon, delta)
    finite = score[np.isfinite(score)]
    return Certificate(
        controller=controller,
        epsilon=float(epsilon),
        delta=float(delta),
        gap=float(gap),
        n_scenarios=n,
        failures=failures,
        bound_violations=int(np.sum(~np.isfinite(score))),
        allowed_failures=k,
        certified=failures <= k,
        risk_bound=risk_bound(n, failures, delta),
        smallest_certified_gap=smallest_certified_gap(score, epsilon, delta),
        mean_gap=float(finite.mean()) if finite.size else float("nan"),
        max_gap=float(finite.max()) if finite.size else float("nan"),
        statement=statement(epsilon, delta, gap),
    )
