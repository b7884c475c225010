"""Closed-loop metrics of the paper's section IV, on per-scenario costs.

Costs are minimized (the reactor's J = -sum x2 is negative).  Per scenario:

* gain of the ideal over nominal   g*_j  = (J_nom_j - J*_j)   / |J_nom_j|
* gain of the learned over nominal g_j   = (J_nom_j - J_ML_j) / |J_nom_j|

Recovered advantage, three readings:

* ``paper``: mean(g) / mean(g*), the paper's 0.245 / 0.312 = 78 %;
* ``ratio_of_means``: (mean J_nom - mean J_ML) / (mean J_nom - mean J*);
* ``median_per_scenario``: the median of (J_nom_j - J_ML_j) / (J_nom_j - J*_j), over
  scenarios whose ideal advantage is not negligible (a per-scenario mean explodes
  when J_nom_j ~ J*_j, so only the median is reported).

Intervals are percentile bootstraps over scenarios.  A closed loop "beats J*" when
J_cl < J* - tolerance: the sign of a local optimum of the ideal's NLP.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

BEATS_TOLERANCE = 1e-6


@dataclass(frozen=True)
class ClosedLoopMetrics:
    n_scenarios: int
    gain_ideal: float  # mean of g*
    gain_learned: float  # mean of g
    recovered_advantage: float  # the paper's reading
    recovered_advantage_ci: tuple[float, float]
    recovered_ratio_of_means: float
    recovered_ratio_of_means_ci: tuple[float, float]
    recovered_median_per_scenario: float
    learned_beats_ideal: int
    nominal_beats_ideal: int

    def as_dict(self) -> dict:
        return asdict(self)


def _check(costs: dict[str, np.ndarray]) -> int:
    sizes = {name: np.asarray(value).shape for name, value in costs.items()}
    if len(set(sizes.values())) != 1 or len(next(iter(sizes.values()))) != 1:
        raise ValueError(f"costs: J_ideal, J_nominal and J_learned must be equal-length vectors, got {sizes}")
    return next(iter(sizes.values()))[0]


def recovered_advantage(j_ideal, j_nominal, j_learned) -> tuple[float, float]:
    """(paper reading, ratio of means) on one set of scenarios."""
    j_ideal, j_nominal, j_learned = map(np.asarray, (j_ideal, j_nominal, j_learned))
    scale = np.abs(j_nominal)
    paper = np.mean((j_nominal - j_learned) / scale) / np.mean((j_nominal - j_ideal) / scale)
    ratio = (j_nominal.mean() - j_learned.mean()) / (j_nominal.mean() - j_ideal.mean())
    return float(paper), float(ratio)


def closed_loop_metrics(
    j_ideal,
    j_nominal,
    j_learned,
    *,
    n_bootstrap: int = 2000,
    seed: int = 0,
    tolerance: float = BEATS_TOLERANCE,
) -> ClosedLoopMetrics:
    j_ideal, j_nominal, j_learned = (np.asarray(a, dtype=float) for a in (j_ideal, j_nominal, j_learned))
    n = _check({"J_ideal": j_ideal, "J_nominal": j_nominal, "J_learned": j_learned})
    if n < 1:
        raise ValueError("costs: need at least one scenario")
    scale = np.abs(j_nominal)
    gain_ideal = (j_nominal - j_ideal) / scale
    gain_learned = (j_nominal - j_learned) / scale
    paper, ratio = recovered_advantage(j_ideal, j_nominal, j_learned)
    rng = np.random.default_rng(seed)
    samples = rng.integers(0, n, size=(n_bootstrap, n))
    boot = np.array([recovered_advantage(j_ideal[s], j_nominal[s], j_learned[s]) for s in samples])
    low, high = np.nanpercentile(boot, [2.5, 97.5], axis=0)
    meaningful = (j_nominal - j_ideal) > 1e-3 * scale
    per_scenario = (j_nominal - j_learned)[meaningful] / (j_nominal - j_ideal)[meaningful]
    return ClosedLoopMetrics(
        n_scenarios=n,
        gain_ideal=float(gain_ideal.mean()),
        gain_learned=float(gain_learned.mean()),
        recovered_advantage=paper,
        recovered_advantage_ci=(float(low[0]), float(high[0])),
        recovered_ratio_of_means=ratio,
        recovered_ratio_of_means_ci=(float(low[1]), float(high[1])),
        recovered_median_per_scenario=float(np.median(per_scenario)) if per_scenario.size else float("nan"),
        learned_beats_ideal=int(np.sum(j_learned < j_ideal - tolerance)),
        nominal_beats_ideal=int(np.sum(j_nominal < j_ideal - tolerance)),
    )
