"""Closed-loop metrics that cannot mislead, on per-scenario costs (minimized; J* the ideal).

Per controller:

* **gap to J***: (J_j - J*_j) / |J*_j| per scenario; its mean with a bootstrap 95 %
  interval, its median, and how many scenarios *tie* with J* (|J_j - J*_j| <=
  ``tolerance`` |J*_j|, default 1e-6: the NLP's tolerance, not a difference) and how
  many *beat* it (J_j < J*_j - tolerance |J*_j|: the ideal solve found a local optimum).
* **recovered advantage over each baseline b**: the ratio of means
  (mean J_b - mean J) / (mean J_b - mean J*) with its interval: 1 recovers all of what
  knowing w would add to b, 0 nothing, < 0 worse than b; and the median of the
  per-scenario ratios (J_b,j - J_j) / (J_b,j - J*_j) over the scenarios where b does not
  tie with J* (those have zero ideal gain: their ratio is undefined, so they are
  counted, not used).
* **the paper's reading** mean(g) / mean(g*) with g_j = (J_b,j - J_j) / |J_b,j|: kept for
  comparison with the paper only.  It divides by each nominal cost, so whenever some
  |J_b,j| is within 1 % of zero (below 1 % of the median |J*|) its text says so.

Intervals are percentile bootstraps over scenarios, paired: every controller and
baseline is resampled with the same scenario indices (seeded), so intervals of
differences are consistent with each other.

:func:`closed_loop_metrics` is the sweep's summary of one cell (learned against the
nominal replay and J*), built from the same functions, bootstrap and tie tolerance as
the reports' :func:`compare_controllers`; docs/metrics.md says where the sweep's former
definitions differed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

TIE_TOLERANCE = 1e-6  # relative to |J*|
NEAR_ZERO_FRACTION = 0.01  # a cost within 1 % of zero: |J| < 1 % of the median |J*|
DEFAULT_BOOTSTRAP = 2000


def _costs(name: str, values, n: int | None = None) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.ndim != 1 or array.size == 0:
        raise ValueError(f"{name}: need a non-empty vector of per-scenario costs, got shape {array.shape}")
    if n is not None and array.size != n:
        raise ValueError(f"{name}: {array.size} costs, expected {n} (one per scenario of J*)")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: costs must be finite ({int(np.sum(~np.isfinite(array)))} are not)")
    return array


def bootstrap_indices(n: int, n_bootstrap: int = DEFAULT_BOOTSTRAP, seed: int = 0) -> np.ndarray:
    if n_bootstrap < 1:
        raise ValueError(f"n_bootstrap: must be >= 1, got {n_bootstrap}")
    return np.random.default_rng(seed).integers(0, n, size=(n_bootstrap, n))


def _interval(samples: np.ndarray) -> tuple[float, float]:
    finite = samples[np.isfinite(samples)]
    if finite.size == 0:
        return float("nan"), float("nan")
    low, high = np.percentile(finite, [2.5, 97.5])
    return float(low), float(high)


@dataclass(frozen=True)
class GapToIdeal:
    mean: float
    ci: tuple[float, float]
    median: float
    ties: int  # |J - J*| <= tolerance |J*|
    beats_ideal: int  # J < J* - tolerance |J*|
    n_scenarios: int
    tolerance: float


def _beats(j: np.ndarray, j_star: np.ndarray, tolerance: float) -> int:
    return int(np.sum(j < j_star - tolerance * np.abs(j_star)))


def relative_gaps(j, j_star) -> np.ndarray:
    """Per-scenario gaps to the ideal, (J_j - J*_j) / |J*_j|."""
    j_star = _costs("J*", j_star)
    j = _costs("J", j, j_star.size)
    if np.any(j_star == 0):
        raise ValueError("J*: a zero ideal cost makes the relative gap undefined")
    return (j - j_star) / np.abs(j_star)


def gap_to_ideal(j, j_star, *, indices: np.ndarray | None = None, tolerance: float = TIE_TOLERANCE) -> GapToIdeal:
    j_star = _costs("J*", j_star)
    j = _costs("J", j, j_star.size)
    if tolerance < 0:
        raise ValueError(f"tolerance: must be >= 0, got {tolerance}")
    scale = np.abs(j_star)
    gap = relative_gaps(j, j_star)
    indices = bootstrap_indices(j.size) if indices is None else indices
    return GapToIdeal(
        mean=float(gap.mean()),
        ci=_interval(gap[indices].mean(axis=1)),
        median=float(np.median(gap)),
        ties=int(np.sum(np.abs(j - j_star) <= tolerance * scale)),
        beats_ideal=_beats(j, j_star, tolerance),
        n_scenarios=int(j.size),
        tolerance=tolerance,
    )


def _ratio_of_means(j, j_base, j_star, tolerance):
    denominator = j_base.mean(axis=-1) - j_star.mean(axis=-1)
    numerator = j_base.mean(axis=-1) - j.mean(axis=-1)
    tiny = tolerance * np.abs(j_star).mean(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.abs(denominator) > tiny, numerator / denominator, np.nan)


@dataclass(frozen=True)
class RecoveredAdvantage:
    baseline: str
    ratio_of_means: float  # nan when the baseline's mean equals J*'s (no advantage to recover)
    ci: tuple[float, float]
    difference: float  # mean J_b - mean J: > 0 means better than the baseline
    difference_ci: tuple[float, float]
    median_per_scenario: float  # over the scenarios where the baseline does not tie with J*
    zero_ideal_gain: int  # scenarios where the baseline ties with J*: ratio undefined, not used
    better_than_baseline: int  # scenarios with J < J_b - tolerance |J*|


def recovered_advantage(
    j,
    j_base,
    j_star,
    *,
    baseline: str = "baseline",
    indices: np.ndarray | None = None,
    tolerance: float = TIE_TOLERANCE,
) -> RecoveredAdvantage:
    j_star = _costs("J*", j_star)
    j = _costs("J", j, j_star.size)
    j_base = _costs(f"J of {baseline}", j_base, j_star.size)
    indices = bootstrap_indices(j.size) if indices is None else indices
    scale = np.abs(j_star)
    ideal_gain = j_base - j_star
    defined = np.abs(ideal_gain) > tolerance * scale
    per_scenario = (j_base - j)[defined] / ideal_gain[defined]
    return RecoveredAdvantage(
        baseline=baseline,
        ratio_of_means=float(_ratio_of_means(j, j_base, j_star, tolerance)),
        ci=_interval(_ratio_of_means(j[indices], j_base[indices], j_star[indices], tolerance)),
        difference=float(j_base.mean() - j.mean()),
        difference_ci=_interval(j_base[indices].mean(axis=1) - j[indices].mean(axis=1)),
        median_per_scenario=float(np.median(per_scenario)) if per_scenario.size else float("nan"),
        zero_ideal_gain=int(np.sum(~defined)),
        better_than_baseline=int(np.sum(j < j_base - tolerance * scale)),
    )


@dataclass(frozen=True)
class PaperReading:
    """mean((J_b - J) / |J_b|) / mean((J_b - J*) / |J_b|), the paper's recovered advantage."""

    baseline: str
    value: float
    gain_ideal: float  # mean of (J_b - J*) / |J_b|
    gain: float  # mean of (J_b - J) / |J_b|
    near_zero_baseline: int  # scenarios with |J_b| below 1 % of the median |J*|

    def text(self) -> str:
        reading = (
            f"paper reading vs {self.baseline}: {self.value:.1%} "
            f"(gain {self.gain:.1%} of ideal gain {self.gain_ideal:.1%})"
        )
        if self.near_zero_baseline:
            reading += (
                f" - CAUTION: {self.near_zero_baseline} scenario(s) have a {self.baseline} cost within "
                f"1 % of zero (|J| < {NEAR_ZERO_FRACTION:.0%} of the median |J*|); this reading divides "
                "by it and is not a measure of the controller"
            )
        return reading


def _paper_gains(j, j_base, j_star):
    """(mean gain, mean ideal gain, their ratio) over the last axis: one set of scenarios or
    a (resample, scenario) array of bootstrap resamples."""
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.abs(j_base)
        gain_ideal = np.mean((j_base - j_star) / scale, axis=-1)
        gain = np.mean((j_base - j) / scale, axis=-1)
        return gain, gain_ideal, np.where(gain_ideal != 0, gain / gain_ideal, np.nan)


def paper_reading(j, j_base, j_star, *, baseline: str = "baseline") -> PaperReading:
    j_star = _costs("J*", j_star)
    j = _costs("J", j, j_star.size)
    j_base = _costs(f"J of {baseline}", j_base, j_star.size)
    near_zero = np.abs(j_base) < NEAR_ZERO_FRACTION * np.median(np.abs(j_star))
    gain, gain_ideal, value = _paper_gains(j, j_base, j_star)
    return PaperReading(
        baseline=baseline,
        value=float(value),
        gain_ideal=float(gain_ideal),
        gain=float(gain),
        near_zero_baseline=int(near_zero.sum()),
    )


@dataclass(frozen=True)
class ControllerComparison:
    name: str
    mean_cost: float
    gap: GapToIdeal
    advantages: dict[str, RecoveredAdvantage] = field(default_factory=dict)
    paper: dict[str, PaperReading] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


def compare_controllers(
    costs: Mapping[str, np.ndarray],
    j_star,
    baselines: Sequence[str],
    *,
    n_bootstrap: int = DEFAULT_BOOTSTRAP,
    seed: int = 0,
    tolerance: float = TIE_TOLERANCE,
) -> dict[str, ControllerComparison]:
    """Every controller against J* and against each baseline (each a key of ``costs``),
    all on one set of paired bootstrap resamples."""
    j_star = _costs("J*", j_star)
    missing = [b for b in baselines if b not in costs]
    if missing:
        raise ValueError(f"baselines: {missing} are not among the controllers {list(costs)}")
    checked = {name: _costs(f"J of {name}", values, j_star.size) for name, values in costs.items()}
    indices = bootstrap_indices(j_star.size, n_bootstrap, seed)
    result = {}
    for name, j in checked.items():
        others = [b for b in baselines if b != name]
        result[name] = ControllerComparison(
            name=name,
            mean_cost=float(j.mean()),
            gap=gap_to_ideal(j, j_star, indices=indices, tolerance=tolerance),
            advantages={
                b: recovered_advantage(j, checked[b], j_star, baseline=b, indices=indices, tolerance=tolerance)
                for b in others
            },
            paper={b: paper_reading(j, checked[b], j_star, baseline=b) for b in others},
        )
    return result


@dataclass(frozen=True)
class ClosedLoopMetrics:
    """The sweep's summary of one cell: the learned feedback against the nominal replay and J*."""

    n_scenarios: int
    gain_ideal: float  # mean of g* = (J_nom - J*) / |J_nom|
    gain_learned: float  # mean of g = (J_nom - J) / |J_nom|
    recovered_advantage: float  # the paper's reading, mean(g) / mean(g*)
    recovered_advantage_ci: tuple[float, float]
    recovered_ratio_of_means: float
    recovered_ratio_of_means_ci: tuple[float, float]
    recovered_median_per_scenario: float  # over the scenarios where the replay does not tie with J*
    learned_beats_ideal: int  # J < J* - tolerance |J*|
    nominal_beats_ideal: int

    def as_dict(self) -> dict:
        return asdict(self)


def closed_loop_metrics(
    j_ideal,
    j_nominal,
    j_learned,
    *,
    n_bootstrap: int = DEFAULT_BOOTSTRAP,
    seed: int = 0,
    tolerance: float = TIE_TOLERANCE,
) -> ClosedLoopMetrics:
    sizes = {
        name: np.shape(value)
        for name, value in (("J_ideal", j_ideal), ("J_nominal", j_nominal), ("J_learned", j_learned))
    }
    if len(set(sizes.values())) != 1:
        raise ValueError(f"costs: J_ideal, J_nominal and J_learned must be equal-length vectors, got {sizes}")
    j_ideal = _costs("J_ideal", j_ideal)
    j_nominal = _costs("J_nominal", j_nominal, j_ideal.size)
    j_learned = _costs("J_learned", j_learned, j_ideal.size)
    indices = bootstrap_indices(j_ideal.size, n_bootstrap, seed)
    advantage = recovered_advantage(
        j_learned, j_nominal, j_ideal, baseline="nominal", indices=indices, tolerance=tolerance
    )
    reading = paper_reading(j_learned, j_nominal, j_ideal, baseline="nominal")
    _, _, resampled = _paper_gains(j_learned[indices], j_nominal[indices], j_ideal[indices])
    return ClosedLoopMetrics(
        n_scenarios=int(j_ideal.size),
        gain_ideal=reading.gain_ideal,
        gain_learned=reading.gain,
        recovered_advantage=reading.value,
        recovered_advantage_ci=_interval(resampled),
        recovered_ratio_of_means=advantage.ratio_of_means,
        recovered_ratio_of_means_ci=advantage.ci,
        recovered_median_per_scenario=advantage.median_per_scenario,
        learned_beats_ideal=_beats(j_learned, j_ideal, tolerance),
        nominal_beats_ideal=_beats(j_nominal, j_ideal, tolerance),
    )


def step_time_summary(seconds) -> dict:
    """Median, 99th percentile and mean of wall times per control step (any shape)."""
    flat = np.asarray(seconds, dtype=float).reshape(-1)
    if flat.size == 0:
        raise ValueError("seconds: no control step timed")
    return {"median_s": float(np.median(flat)), "p99_s": float(np.percentile(flat, 99)), "mean_s": float(flat.mean())}


def _seconds(value: float) -> str:
    if not np.isfinite(value):
        return "-"
    for unit, factor in (("s", 1.0), ("ms", 1e-3), ("µs", 1e-6)):
        if value >= factor:
            return f"{value / factor:.3g} {unit}"
    return f"{value * 1e9:.3g} ns"


def comparison_table(
    comparisons: Mapping[str, ControllerComparison],
    j_star,
    *,
    headline: str,
    knows: Mapping[str, str] | None = None,
    step_times: Mapping[str, Mapping[str, float]] | None = None,
) -> str:
    """One Markdown table: what each controller knows, mean cost, gap to J* [95 % CI],
    ties, recovered advantage over ``headline`` [95 % CI] and its per-scenario median,
    time per control step (median / p99 / mean); then the paper's readings, flagged."""
    knows, step_times = knows or {}, step_times or {}
    j_star = _costs("J*", j_star)
    tolerance = next(iter(comparisons.values())).gap.tolerance
    lines = [
        f"| controller | knows | mean J | gap to J* [95 % CI] | ties / beats J* | "
        f"advantage recovered over {headline} [95 % CI] | median per scenario | step time median / p99 / mean |",
        "|---|---|---|---|---|---|---|---|",
        f"| ideal (J*) | x0, w | {j_star.mean():.3f} | 0 | - | 1 | - | - |",
    ]
    for name, c in comparisons.items():
        a = c.advantages.get(headline)
        advantage = f"{a.ratio_of_means:.1%} [{a.ci[0]:.1%}, {a.ci[1]:.1%}]" if a else "(baseline)"
        median = f"{a.median_per_scenario:.1%}" if a else "-"
        t = step_times.get(name)
        timing = (
            f"{_seconds(t['median_s'])} / {_seconds(t['p99_s'])} / {_seconds(t.get('mean_s', np.nan))}" if t else "-"
        )
        lines.append(
            f"| {name} | {knows.get(name, '?')} | {c.mean_cost:.3f} | {c.gap.mean:.2%} "
            f"[{c.gap.ci[0]:.2%}, {c.gap.ci[1]:.2%}] | {c.gap.ties} / {c.gap.beats_ideal} | {advantage} | "
            f"{median} | {timing} |"
        )
    lines.append("")
    lines.append(
        f"Ties with J*: |J - J*| <= {tolerance:g} |J*|; n = {j_star.size} scenarios; intervals: "
        "paired percentile bootstrap over scenarios."
    )
    for name, c in comparisons.items():
        for reading in c.paper.values():
            lines.append(f"- {name}: {reading.text()}")
    return "\n".join(lines)
