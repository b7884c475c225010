"""Binning optimal inputs into classes, and classes back into inputs (paper, eq. 18)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class InputBins:
    """Class c (1-based) holds u with thresholds[c-2] < u <= thresholds[c-1].

    The paper's: 1 if u <= 0.075, 2 if 0.075 < u <= 0.14, 3 otherwise, applied as
    u in {0.049, 0.11, 0.449}.
    """

    thresholds: tuple[float, ...] = (0.075, 0.14)
    values: tuple[float, ...] = (0.049, 0.11, 0.449)

    def __post_init__(self) -> None:
        if len(self.values) != len(self.thresholds) + 1:
            raise ValueError(
                f"values: need len(thresholds) + 1 = {len(self.thresholds) + 1} class values, got {len(self.values)}"
            )
        if np.any(np.diff(self.thresholds) <= 0):
            raise ValueError(f"thresholds: must be strictly increasing, got {self.thresholds}")

    @property
    def classes(self) -> np.ndarray:
        return np.arange(1, len(self.values) + 1)

    def classify(self, u: np.ndarray) -> np.ndarray:
        return np.searchsorted(np.asarray(self.thresholds), np.asarray(u), side="left") + 1

    def input_of(self, label: np.ndarray) -> np.ndarray:
        return np.asarray(self.values)[np.asarray(label, dtype=int) - 1]


PAPER_BINS = InputBins()
