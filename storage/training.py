"""Training sets for any (M, m), derived on demand from a campaign store.

Samples (paper eq. 14-15): for every solved scenario and k = M ... M+m-1, the
features are the window ``[y_k, y_{k-1}, ..., y_{k-M}]`` (control.windows, the same
function the closed-loop controller uses) and the target is u*_k.  Nothing derived
is stored; the scenario id and k of every sample are kept so splits can be made by
scenario.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import xarray as xr

from control.labels import InputBins
from control.model import get_model
from control.windows import (
    output_windows,
    past_input_feature_names,
    past_input_windows,
    window_feature_names,
)
from storage import schema


@dataclass(frozen=True)
class TrainingSet:
    features: np.ndarray  # (n_samples, (M+1) n_y)
    targets: np.ndarray  # (n_samples,) class labels, or (n_samples, n_u) raw inputs
    scenario: np.ndarray  # (n_samples,) scenario id of each sample
    k: np.ndarray  # (n_samples,) time index of each sample
    M: int
    m: int
    feature_names: tuple[str, ...]
    target_kind: str
    bins: InputBins | None

    def __len__(self) -> int:
        return self.features.shape[0]


def check_window_lengths(M: int, m: int, horizon: int) -> None:
    """Reject (M, m) that do not fit an N-step trajectory, naming the field and range."""
    if not isinstance(M, (int, np.integer)) or M < 0:
        raise ValueError(f"M: must be an integer >= 0, got {M!r}")
    if not isinstance(m, (int, np.integer)) or m < 1:
        raise ValueError(f"m: must be an integer >= 1, got {m!r}")
    if M + m > horizon:
        raise ValueError(
            f"M + m: must be <= N = {horizon} (the last sample's target is u*_(M+m-1)), "
            f"got M = {M}, m = {m}; allowed m for this M is 1..{horizon - M}"
            if M < horizon
            else f"M: must be < N = {horizon}, got {M}"
        )


def derive_training_set(
    ds: xr.Dataset,
    M: int,
    m: int,
    *,
    targets: Literal["classes", "inputs"] = "classes",
    bins: InputBins | None = None,
    scenarios: np.ndarray | None = None,
    past_inputs: bool = False,
) -> TrainingSet:
    """Features and targets of the solved scenarios of ``ds`` (a store's Dataset).

    Class targets use ``bins``, by default the input classes the store's model declares.

    With ``past_inputs`` the features go beyond the paper: the output window is
    followed by the M inputs applied before k, ``[u_{k-1}, ..., u_{k-M}]``.
    """
    horizon = ds.sizes["time"] - 1
    check_window_lengths(M, m, horizon)
    if targets not in ("classes", "inputs"):
        raise ValueError(f"targets: must be 'classes' or 'inputs', got {targets!r}")
    status = ds["status"].values
    solved = np.isin(status, schema.SOLVED_CODES)
    ids = ds["scenario"].values[solved]
    if scenarios is not None:
        ids = ids[np.isin(ids, np.asarray(scenarios))]
    if targets == "classes" and ds.sizes["input"] != 1:
        raise ValueError("targets: 'classes' needs a single-input model; use 'inputs'")
    if targets == "classes" and bins is None:
        bins = get_model(ds.attrs["model"]).input_bins
        if bins is None:
            raise ValueError(f"bins: model {ds.attrs['model']!r} declares no input classes; "
                             "pass bins or use targets='inputs'")
    # Only the times that feed a window or a target are read from the store.
    y = ds["y"].sel(scenario=ids).isel(time=slice(0, M + m)).values  # (S, M+m, n_y)
    u = ds["u"].sel(scenario=ids).isel(time=slice(M, M + m)).values  # (S, m, n_u)
    windows = output_windows(y, M)  # (S, m, (M+1) n_y)
    names = window_feature_names([str(name) for name in ds["output"].values], M)
    if past_inputs:
        history = ds["u"].sel(scenario=ids).isel(time=slice(0, M + m - 1)).values
        windows = np.concatenate([windows, past_input_windows(history, M)[:, :m]], axis=2)
        names += past_input_feature_names([str(name) for name in ds["input"].values], M)
    n_samples = ids.size * m
    features = windows.reshape(n_samples, -1)
    raw = u.reshape(n_samples, -1)
    target_values = bins.classify(raw[:, 0]) if targets == "classes" else raw
    return TrainingSet(
        features=features,
        targets=target_values,
        scenario=np.repeat(ids, m),
        k=np.tile(np.arange(M, M + m), ids.size),
        M=int(M),
        m=int(m),
        feature_names=tuple(names),
        target_kind=targets,
        bins=bins if targets == "classes" else None,
    )
