"""Training sets for any (M, m), derived on demand from a campaign store.

Samples (paper eq. 14-15): for every solved scenario and k = M ... M+m-1, the
features are the window ``[y_k, y_{k-1}, ..., y_{k-M}]`` (closed_loop.windows, the same
function the closed-loop controller uses) and the target is u*_k.  Nothing derived
is stored; the scenario id and k of every sample are kept so splits can be made by
scenario.

A relabel store (optimal_control.relabel: the OCP from the states a controller visited) gives
the samples the paper would take from its trajectory after the switch: for k = k_j ...
k_j + m - 1 (and k >= M, k < N), the window of outputs along it (the closed loop's up
to k_j, the relabel's optimum after) and the optimal input u*_k.
:func:`derive_training_sets` joins a campaign and any number of relabel rounds.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import xarray as xr

from closed_loop.features import FeatureMap, trajectory_features
from closed_loop.windows import (
    output_windows,
    past_input_feature_names,
    past_input_windows,
    window_feature_names,
)
from learning.learners import scenarios_within_budget
from plants.labels import Bins
from plants.model import get_model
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
    bins: Bins | None
    store: np.ndarray | None = None  # (n_samples,) index of the sample's store in a union

    def __len__(self) -> int:
        return self.features.shape[0]

    @property
    def groups(self) -> np.ndarray:
        """One id per (store, scenario): what a split by scenario keeps together."""
        if self.store is None:
            return self.scenario
        return self.store.astype(np.int64) * (int(self.scenario.max(initial=0)) + 1) + self.scenario


def check_window_lengths(M: int, m: int, horizon: int) -> None:
    """Reject (M, m) that do not fit an N-step trajectory, naming the field and range."""
    # A bool is an int to Python: M=True would silently be M = 1.
    if isinstance(M, (bool, np.bool_)) or not isinstance(M, (int, np.integer)) or M < 0:
        raise ValueError(f"M: must be an integer >= 0, got {M!r}")
    if isinstance(m, (bool, np.bool_)) or not isinstance(m, (int, np.integer)) or m < 1:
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
    bins: Bins | None = None,
    scenarios: np.ndarray | None = None,
    past_inputs: bool = False,
    feature_map: FeatureMap | None = None,
) -> TrainingSet:
    """Features and targets of the solved scenarios of ``ds`` (a store's Dataset).

    Class targets use ``bins``, by default the input classes the store's model declares
    (several inputs: one label per combination of their classes, see PerInputBins).

    With ``past_inputs`` the features go beyond the paper: the output window is
    followed by the M inputs applied before k, ``[u_{k-1}, ..., u_{k-M}]``.

    ``feature_map`` (:mod:`closed_loop.features`, default the paper's window): the same
    samples k = M .. M+m-1 with another map's features, computed from the stored
    trajectories (an estimator runs over the outputs the closed loop would have seen).
    """
    horizon = ds.sizes["time"] - 1
    check_window_lengths(M, m, horizon)
    if targets not in ("classes", "inputs"):
        raise ValueError(f"targets: must be 'classes' or 'inputs', got {targets!r}")
    ids = ds["scenario"].values[schema.solved_mask(ds["status"].values)]
    if scenarios is not None:
        ids = ids[np.isin(ids, np.asarray(scenarios))]
    class_bins = _class_bins(ds, bins) if targets == "classes" else None
    if feature_map is not None and feature_map.name != "window":
        if past_inputs:
            raise ValueError("past_inputs: only with the window feature map")
        return _mapped_training_set(ds, ids, M, m, feature_map, targets, class_bins)
    features, names, u, k = _window_features(ds, ids, M, m, past_inputs)
    if "switch_time" in ds:
        switch = ds["switch_time"].sel(scenario=ids).values[:, None]
        taken = (k >= switch) & (k < switch + m)
    else:
        taken = np.ones(k.shape, dtype=bool)
    return _samples(features, u, ids, k, taken, M, m, names, targets, class_bins)


def _class_bins(ds: xr.Dataset, bins: Bins | None) -> Bins:
    """``bins``, else the input classes the store's model declares; they must classify
    every input of the store."""
    if bins is None:
        bins = get_model(ds.attrs["model"]).input_bins
        if bins is None:
            raise ValueError(
                f"bins: model {ds.attrs['model']!r} declares no input classes; pass bins or use targets='inputs'"
            )
    if bins.n_inputs != ds.sizes["input"]:
        raise ValueError(
            f"bins: classify {bins.n_inputs} input(s), the store has {ds.sizes['input']}; "
            "give one InputBins per input (PerInputBins) or use targets='inputs'"
        )
    return bins


def _window_features(
    ds: xr.Dataset, ids: np.ndarray, M: int, m: int, past_inputs: bool
) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray]:
    """The paper's window of every k = M ..., of the scenarios ``ids``: (features (S, K, F),
    their names, u_k (S, K, n_u), k (S, K)).

    Only the times that feed a window or a target are read from the store: k in
    [M, M + m) for a campaign, up to the horizon for a relabel."""
    horizon = ds.sizes["time"] - 1
    last = horizon if "switch_time" in ds else M + m
    y = ds["y"].sel(scenario=ids).isel(time=slice(0, last)).values  # (S, last, n_y)
    u = ds["u"].sel(scenario=ids).isel(time=slice(M, last)).values  # (S, last - M, n_u)
    windows = output_windows(y, M)  # (S, last - M, (M+1) n_y): k = M ... last - 1
    names = window_feature_names([str(name) for name in ds["output"].values], M)
    if past_inputs:
        history = ds["u"].sel(scenario=ids).isel(time=slice(0, last - 1)).values
        windows = np.concatenate([windows, past_input_windows(history, M)[:, : last - M]], axis=2)
        names += past_input_feature_names([str(name) for name in ds["input"].values], M)
    k = np.broadcast_to(np.arange(M, last), windows.shape[:2])
    return windows, names, u, k


def _samples(
    features: np.ndarray,
    u: np.ndarray,
    ids: np.ndarray,
    k: np.ndarray,
    taken: np.ndarray,
    M: int,
    m: int,
    names,
    targets: Literal["classes", "inputs"],
    bins: Bins | None,
) -> TrainingSet:
    """The training set of the (scenario, k) that ``taken`` marks; class targets where
    ``bins`` are given."""
    raw = u[taken]
    return TrainingSet(
        features=features[taken],
        targets=raw if bins is None else bins.label(raw),
        scenario=np.broadcast_to(ids[:, None], k.shape)[taken],
        k=k[taken],
        M=int(M),
        m=int(m),
        feature_names=tuple(names),
        target_kind=targets,
        bins=bins,
    )


def _mapped_training_set(
    ds: xr.Dataset,
    ids: np.ndarray,
    M: int,
    m: int,
    feature_map: FeatureMap,
    targets: Literal["classes", "inputs"],
    bins: Bins | None,
) -> TrainingSet:
    model = get_model(ds.attrs["model"])
    horizon = ds.sizes["time"] - 1
    selected = ds.sel(scenario=ids)
    x = selected["x"].values
    u = selected["u"].isel(time=slice(0, horizon)).values
    w = selected["w"].values
    features = trajectory_features(feature_map, model, x, u, w)  # (S, N, F): k = 0 .. N-1
    k = np.broadcast_to(np.arange(horizon), features.shape[:2])
    if "switch_time" in ds:
        switch = selected["switch_time"].values[:, None]
        taken = (k >= np.maximum(switch, M)) & (k < switch + m)
    else:
        taken = (k >= M) & (k < M + m)
    return _samples(features, u, ids, k, taken, M, m, feature_map.names(model), targets, bins)


def derive_training_sets(datasets, M: int, m: int, *, relabel_m: int | None = None, **options) -> TrainingSet:
    """One training set from several stores (a campaign and its relabel rounds): the
    concatenation, in order, of :func:`derive_training_set` of each, with ``store``
    telling which store each sample came from.  ``relabel_m``: samples per relabel
    (default m).  Every store must share the model and the horizon; ``options`` are
    :func:`derive_training_set`'s."""
    datasets = list(datasets)
    if not datasets:
        raise ValueError("datasets: need at least one store")
    shapes = {(ds.attrs.get("model"), ds.sizes["time"]) for ds in datasets}
    if len(shapes) != 1:
        raise ValueError(f"datasets: the stores must share model and horizon, got {sorted(shapes)}")
    parts = [
        derive_training_set(ds, M, relabel_m if relabel_m and "switch_time" in ds else m, **options) for ds in datasets
    ]
    first = parts[0]
    return TrainingSet(
        features=np.concatenate([part.features for part in parts]),
        targets=np.concatenate([part.targets for part in parts]),
        scenario=np.concatenate([part.scenario for part in parts]),
        k=np.concatenate([part.k for part in parts]),
        M=first.M,
        m=first.m,
        feature_names=first.feature_names,
        target_kind=first.target_kind,
        bins=first.bins,
        store=np.concatenate([np.full(len(part), index, dtype=np.int32) for index, part in enumerate(parts)]),
    )


#: Scenarios read at once by :func:`training_set_blocks`: a block of the reactor's
#: (N = 250) outputs and inputs is about 40 MB, its samples at (M, m) = (10, 200) 180 MB.
SCENARIOS_PER_BLOCK = 10_000


def training_set_blocks(
    ds: xr.Dataset, M: int, m: int, *, scenarios_per_block: int = SCENARIOS_PER_BLOCK, **options
) -> Iterator[TrainingSet]:
    """:func:`derive_training_set` of ``ds``, a block of scenarios at a time, in scenario
    order: their concatenation is the training set of the whole store, and memory holds
    one block (``ds`` opened lazily, as :meth:`TrajectoryStore.dataset` does).  Blocks
    without a solved scenario are skipped; ``options`` are :func:`derive_training_set`'s."""
    if isinstance(scenarios_per_block, bool) or not isinstance(scenarios_per_block, int) or scenarios_per_block < 1:
        raise ValueError(f"scenarios_per_block: must be an integer >= 1, got {scenarios_per_block!r}")
    check_window_lengths(M, m, ds.sizes["time"] - 1)
    for start in range(0, ds.sizes["scenario"], scenarios_per_block):
        block = derive_training_set(ds.isel(scenario=slice(start, start + scenarios_per_block)), M, m, **options)
        if len(block):
            yield block


def samples_per_scenario(ds: xr.Dataset, M: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """(ids of the solved scenarios, samples :func:`derive_training_set` takes from each),
    from the status (and a relabel store's switch times) alone."""
    check_window_lengths(M, m, ds.sizes["time"] - 1)
    solved = schema.solved_mask(ds["status"].values)
    ids = ds["scenario"].values[solved]
    if "switch_time" not in ds:
        return ids, np.full(ids.shape, m, dtype=np.int64)
    horizon = ds.sizes["time"] - 1
    switch = ds["switch_time"].values[solved].astype(np.int64)
    return ids, np.clip(np.minimum(switch + m, horizon) - np.maximum(switch, M), 0, None)


def derive_training_set_within(
    ds: xr.Dataset,
    M: int,
    m: int,
    *,
    max_samples: int,
    seed: int = 0,
    scenarios_per_block: int = SCENARIOS_PER_BLOCK,
    **options,
) -> TrainingSet:
    """The training set of ``ds`` with at most ``max_samples`` samples, derived a block at
    a time: every sample when they fit, else the samples of the scenarios that
    :func:`learning.learners.scenarios_within_budget` keeps for ``seed`` (whole
    scenarios, a pure function of (seed, scenario id)).  Memory holds one block and the
    kept samples.  With the window features only (``feature_map`` None or the window)."""
    if options.get("scenarios") is not None:
        raise ValueError("scenarios: chosen here by the budget; subset ds instead")
    ids, counts = samples_per_scenario(ds, M, m)
    kept = scenarios_within_budget(ids, counts, max_samples, seed)
    blocks = list(training_set_blocks(ds, M, m, scenarios_per_block=scenarios_per_block, scenarios=kept, **options))
    if not blocks:
        return derive_training_set(ds, M, m, scenarios=kept, **options)
    first = blocks[0]
    return replace(
        first,
        features=np.concatenate([block.features for block in blocks]),
        targets=np.concatenate([block.targets for block in blocks]),
        scenario=np.concatenate([block.scenario for block in blocks]),
        k=np.concatenate([block.k for block in blocks]),
    )
