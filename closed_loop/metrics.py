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

The every-controller table is taken from the comparisons in one place,
:func:`controller_rows` (plain dicts); the report renders them
(:func:`controller_rows_markdown`) and so does the dashboard (dashboards.views), so the
two cannot show different figures.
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


def seconds_text(value: float | None, missing: str = "-") -> str:
    """A wall time in the unit that keeps three significant digits readable; ``missing``
    where none was recorded (None or not finite)."""
    if value is None or not np.isfinite(value):
        return missing
    for unit, factor in (("s", 1.0), ("ms", 1e-3), ("µs", 1e-6)):
        if value >= factor:
            return f"{value / factor:.3g} {unit}"
    return f"{value * 1e9:.3g} ns"


def _advantage_row(advantage: RecoveredAdvantage | None) -> dict | None:
    if advantage is None:
        return None
    return {
        "baseline": advantage.baseline,
        "value": advantage.ratio_of_means,
        "low": advantage.ci[0],
        "high": advantage.ci[1],
        "median": advantage.median_per_scenario,
    }


def controller_rows(
    comparisons: Mapping[str, ControllerComparison],
    *,
    headline: str | None = None,
    paper_nominal: str | None = None,
    knows: Mapping[str, str] | None = None,
    step_times: Mapping[str, Mapping[str, float]] | None = None,
) -> list[dict]:
    """The every-controller table as plain rows, one per controller: the only place its
    numbers are taken from the comparisons, so the report (:func:`controller_rows_markdown`)
    and the dashboard render the same figures.  Each row: ``controller``, ``knows``,
    ``mean_J``; the gap to J* (``gap``, ``gap_low``, ``gap_high``, ``gap_median``,
    ``ties``, ``beats_ideal``, ``n`` scenarios, tie ``tolerance``); the advantage
    recovered over ``headline`` and over ``paper_nominal`` (``vs_headline``,
    ``vs_paper``: ``baseline``, ``value`` the ratio of means, ``low``, ``high``,
    ``median`` per scenario; None where the controller is that baseline or it is not
    given); the time per step (``median_s``, ``p99_s``, ``mean_s``; None when not
    timed); the paper's readings (``paper_readings``, :class:`PaperReading` as dicts)."""
    knows, step_times = knows or {}, step_times or {}
    rows = []
    for name, c in comparisons.items():
        t = step_times.get(name)
        rows.append(
            {
                "controller": name,
                "knows": knows.get(name, "?"),
                "mean_J": c.mean_cost,
                "gap": c.gap.mean,
                "gap_low": c.gap.ci[0],
                "gap_high": c.gap.ci[1],
                "gap_median": c.gap.median,
                "ties": c.gap.ties,
                "beats_ideal": c.gap.beats_ideal,
                "n": c.gap.n_scenarios,
                "tolerance": c.gap.tolerance,
                "vs_headline": _advantage_row(c.advantages.get(headline)) if headline else None,
                "vs_paper": _advantage_row(c.advantages.get(paper_nominal)) if paper_nominal else None,
                "median_s": t["median_s"] if t else None,
                "p99_s": t["p99_s"] if t else None,
                "mean_s": t.get("mean_s") if t else None,
                "paper_readings": [asdict(reading) for reading in c.paper.values()],
            }
        )
    return rows


def _markdown_row(row: dict) -> str:
    a = row["vs_headline"]
    advantage = f"{a['value']:.1%} [{a['low']:.1%}, {a['high']:.1%}]" if a else "(baseline)"
    median = f"{a['median']:.1%}" if a else "-"
    timed = row["median_s"] is not None
    timing = " / ".join(seconds_text(row[key]) for key in ("median_s", "p99_s", "mean_s")) if timed else "-"
    return (
        f"| {row['controller']} | {row['knows']} | {row['mean_J']:.3f} | {row['gap']:.2%} "
        f"[{row['gap_low']:.2%}, {row['gap_high']:.2%}] | {row['ties']} / {row['beats_ideal']} | {advantage} | "
        f"{median} | {timing} |"
    )


def controller_rows_markdown(rows: Sequence[dict], *, j_star_mean: float, headline: str) -> str:
    """The report's Markdown of :func:`controller_rows` (``headline``: the baseline their
    ``vs_headline`` is over): what each controller knows, mean cost, gap to J* [95 % CI],
    ties, recovered advantage over ``headline`` [95 % CI] and its per-scenario median,
    time per control step (median / p99 / mean); then the paper's readings, flagged."""
    lines = [
        f"| controller | knows | mean J | gap to J* [95 % CI] | ties / beats J* | "
        f"advantage recovered over {headline} [95 % CI] | median per scenario | step time median / p99 / mean |",
        "|---|---|---|---|---|---|---|---|",
        f"| ideal (J*) | x0, w | {j_star_mean:.3f} | 0 | - | 1 | - | - |",
        *(_markdown_row(row) for row in rows),
        "",
        f"Ties with J*: |J - J*| <= {rows[0]['tolerance']:g} |J*|; n = {rows[0]['n']} scenarios; intervals: "
        "paired percentile bootstrap over scenarios.",
    ]
    for row in rows:
        for reading in row["paper_readings"]:
            lines.append(f"- {row['controller']}: {PaperReading(**reading).text()}")
    return "\n".join(lines)


def comparison_table(
    comparisons: Mapping[str, ControllerComparison],
    j_star,
    *,
    headline: str,
    knows: Mapping[str, str] | None = None,
    step_times: Mapping[str, Mapping[str, float]] | None = None,
) -> str:
    """:func:`controller_rows_markdown` of the :func:`controller_rows` of ``comparisons``."""
    j_star = _costs("J*", j_star)
    rows = controller_rows(comparisons, headline=headline, knows=knows, step_times=step_times)
    return controller_rows_markdown(rows, j_star_mean=float(j_star.mean()), headline=headline)
