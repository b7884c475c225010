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

    @property
    def n_inputs(self) -> int:
        return 1

    def label(self, u: np.ndarray) -> np.ndarray:
        """Labels (n,) of inputs (n, 1): what a classifier learns."""
        return self.classify(np.asarray(u).reshape(-1, 1)[:, 0])

    def inputs(self, label: np.ndarray) -> np.ndarray:
        """Inputs (n, 1) a classifier's labels (n,) apply."""
        return self.input_of(label)[:, None]

    def to_dict(self) -> dict:
        return {"thresholds": list(self.thresholds), "values": list(self.values)}


@dataclass(frozen=True)
class PerInputBins:
    """Classes of a vector input: each input has its own :class:`InputBins`.

    A classifier learns one label per combination of the inputs' classes (label
    ``1 + c_0 n_1 n_2 ... + c_1 n_2 ... + ...`` for 0-based classes ``c_i``, the first
    input slowest), so every learner, score and export stays single-output; the
    combination decodes back to one class value per input.
    """

    per_input: tuple[InputBins, ...]

    def __post_init__(self) -> None:
        if not self.per_input or not all(isinstance(b, InputBins) for b in self.per_input):
            raise ValueError("per_input: need one InputBins per input")

    @property
    def n_inputs(self) -> int:
        return len(self.per_input)

    @property
    def _shape(self) -> tuple[int, ...]:
        return tuple(len(b.values) for b in self.per_input)

    @property
    def classes(self) -> np.ndarray:
        return np.arange(1, int(np.prod(self._shape)) + 1)

    def label(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=float).reshape(-1, self.n_inputs)
        each = [b.classify(u[:, i]) - 1 for i, b in enumerate(self.per_input)]
        return np.ravel_multi_index(each, self._shape) + 1

    def inputs(self, label: np.ndarray) -> np.ndarray:
        each = np.unravel_index(np.asarray(label, dtype=int).reshape(-1) - 1, self._shape)
        return np.stack([b.input_of(c + 1) for b, c in zip(self.per_input, each, strict=True)], axis=1)

    def to_dict(self) -> dict:
        return {"per_input": [b.to_dict() for b in self.per_input]}


Bins = InputBins | PerInputBins


def bins_from_dict(description: dict | None) -> Bins | None:
    """The inverse of ``to_dict`` (an exported controller's ``bins``)."""
    if description is None:
        return None
    if "per_input" in description:
        return PerInputBins(tuple(_input_bins_from_dict(b) for b in description["per_input"]))
    return _input_bins_from_dict(description)


def _input_bins_from_dict(description: dict) -> InputBins:
    if "per_input" in description:
        raise ValueError("per_input: need one InputBins per input")
    return InputBins(tuple(description["thresholds"]), tuple(description["values"]))


PAPER_BINS = InputBins()
