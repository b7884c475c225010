"""Scenario sampling: q = (x0, w) as a pure function of (campaign seed, scenario id).

Each scenario owns a random stream seeded by ``SeedSequence([seed, scenario_id])``,
so its draw does not depend on which other scenarios are drawn with it, on the
chunk size or on the worker that draws it.

x0 is uniform in the model's box X0.  w_i = (1 + nu_i) w0_i with nu_i ~ N(0, sigma_i).
A draw with some w_i <= 0 is unphysical (the rates become negative; the paper's
reactor has e^(-w3/x3)) and is **redrawn** from the same scenario stream until every
w_i > 0: the sampled law is the normal truncated to the positive orthant.  The number
of redraws is returned and stored (variable ``w_redraws``), so a user sees which
scenarios came from the tail.  ``nominal_w=True`` fixes w = w0 (the nominal
controller's data), with x0 drawn exactly as in the sampled campaign of the same seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plants.model import PlantModel

MAX_REDRAWS = 1000


@dataclass(frozen=True)
class ScenarioDraws:
    scenario: np.ndarray  # (n,) int64
    x0: np.ndarray  # (n, n_x)
    w: np.ndarray  # (n, n_w)
    w_redraws: np.ndarray  # (n,) int32


def _scenario_rng(seed: int, scenario_id: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(scenario_id)]))


def draw_scenario(
    model: PlantModel,
    seed: int,
    scenario_id: int,
    *,
    nominal_w: bool = False,
    w_sigma: tuple[float, ...] | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """(x0, w, redraws) of one scenario."""
    if scenario_id < 0:
        raise ValueError(f"scenario_id: must be >= 0, got {scenario_id}")
    rng = _scenario_rng(seed, scenario_id)
    x0 = rng.uniform(np.asarray(model.x0_lower), np.asarray(model.x0_upper))
    w0 = np.asarray(model.w_nominal, dtype=float)
    sigma = np.asarray(model.w_sigma if w_sigma is None else w_sigma, dtype=float)
    # nu is drawn even for a nominal campaign, so x0 and the stream are the same as
    # in the sampled campaign with the same seed.
    for redraws in range(MAX_REDRAWS):  # noqa: B007 - returned after the loop
        w = (1.0 + rng.normal(0.0, sigma)) * w0
        if np.all(w > 0):
            break
    else:  # pragma: no cover - needs sigma of order 1e3
        raise ValueError(
            f"w_sigma: {MAX_REDRAWS} draws of scenario {scenario_id} all had some w <= 0; "
            f"sigma {sigma.tolist()} is far too wide"
        )
    if nominal_w:
        return x0, w0.copy(), 0
    return x0, w, redraws


def draw_scenarios(
    model: PlantModel,
    seed: int,
    scenario_ids,
    *,
    nominal_w: bool = False,
    w_sigma: tuple[float, ...] | None = None,
) -> ScenarioDraws:
    ids = np.asarray(scenario_ids, dtype=np.int64).reshape(-1)
    x0 = np.empty((ids.size, model.n_x))
    w = np.empty((ids.size, model.n_w))
    redraws = np.empty(ids.size, dtype=np.int32)
    for i, scenario_id in enumerate(ids):
        x0[i], w[i], redraws[i] = draw_scenario(model, seed, int(scenario_id), nominal_w=nominal_w, w_sigma=w_sigma)
    return ScenarioDraws(ids, x0, w, redraws)
