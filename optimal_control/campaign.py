"""What defines a campaign's content: the typed config every layer agrees on.

Two campaigns with equal :class:`CampaignSpec` produce the same store (up to wall
times), whatever the chunking or the cluster.  How a campaign is *executed* (store
URL, chunk size, Dask address, workers) is not part of it.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictBool, ValidationInfo, field_validator, model_validator

from plants.model import MODEL_HELP, ModelNotAvailable, PlantModel, get_model, trust_model

#: Validation context of a config read from a store: its model name is data, not a
#: request to import code (see :meth:`CampaignSpec.from_stored_json`).
STORED = {"stored": True}

IpoptValue = int | float | str
_NON_FINITE_WORDS = {"nan", "inf", "infinity"}
InitialGuess = Literal["mid", "upper", "lower", "lower_then_upper"]


def _one_start() -> list[InitialGuess]:
    return ["mid"]


@dataclass(frozen=True)
class CampaignGrid:
    """What a campaign takes from its model where it leaves a field empty: N steps of
    dt, the RK4 substeps per step, and the relative dispersion of w."""

    horizon: int
    dt: float
    substeps: int
    w_sigma: tuple[float, ...]


class RelabelSpec(BaseModel):
    """What makes a campaign a *relabel* of states a controller visited (on-policy data).

    The campaign's seed and model draw a cloud of ``cloud_size`` (x0, w); a controller
    ran in closed loop on each, and every (cloud scenario j, switch time k) is one
    scenario of the campaign, row ``j * len(switch_times) + i``: the OCP from x0 with its
    first k inputs fixed to the ones the controller applied.  Those inputs are data, in
    the store's ``applied_u``; ``applied_digest`` (their SHA-256) makes a resume with
    other inputs a config mismatch."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    round: Annotated[int, Field(ge=1, le=1000)] = Field(description="Aggregation round (1 = the first relabel).")
    controller: Annotated[str, Field(min_length=1, max_length=500)] = Field(
        description="What produced the applied inputs (learner, M, m, seed, training rounds)."
    )
    cloud_size: Annotated[int, Field(ge=1, le=1_000_000)] = Field(
        description="Scenarios (x0, w) the controller ran on."
    )
    switch_times: list[Annotated[int, Field(ge=1)]] = Field(
        min_length=1, description="Steps k after which the OCP takes over, increasing."
    )
    applied_digest: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")] = Field(
        description="SHA-256 of the applied inputs (the store's applied_u, float64)."
    )
    starts: Literal["continuation", "continuation_and_guesses"] = Field(
        "continuation_and_guesses",
        description="Starts of each relabel: the controller's continuation only, or it and then the "
        "campaign's initial_guesses (lowest cost wins; about twice the solve time).",
    )

    @field_validator("switch_times")
    @classmethod
    def _increasing(cls, times):
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ValueError(f"switch_times: must be strictly increasing, got {times}")
        return times


class CampaignSpec(BaseModel):
    """A campaign of deterministic OCP solves, one per sampled (x0, w)."""

    # allow_inf_nan: a NaN or infinite dt, sigma or IPOPT option is refused as
    # "not a finite number", before any range check could word it confusingly.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    model: str = Field("parallel_reactor", description=MODEL_HELP)
    n_scenarios: Annotated[int, Field(ge=1, le=10_000_000)] = Field(
        48, description="Number of sampled (x0, w) scenarios, each one NLP solve."
    )
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = Field(
        0, description="Campaign seed; scenario i draws from the stream (seed, i)."
    )
    horizon: Annotated[int, Field(ge=1, le=100_000)] | None = Field(
        None, description="Prediction horizon N in steps; the model's default if empty."
    )
    dt: Annotated[float, Field(gt=0)] | None = Field(
        None, description="Sampling period in model time units; the model's default if empty."
    )
    substeps: Annotated[int, Field(ge=1, le=1000)] | None = Field(
        None, description="RK4 substeps per sampling period; the model's proven default if empty."
    )
    w_sigma: list[Annotated[float, Field(ge=0)]] | None = Field(
        None, description="Relative standard deviations of w, one per parameter; the model's if empty."
    )
    nominal_w: StrictBool = Field(
        False, description="Fix w at its nominal value (training data of the nominal controller)."
    )
    ipopt_options: dict[str, IpoptValue] = Field(
        default_factory=dict, description='Extra IPOPT options, e.g. {"tol": 1e-8}.'
    )
    nlp_solver: Literal["fatrop", "ipopt"] = Field(
        "fatrop", description="Primary NLP solver (IPOPT rescues a failed fatrop solve)."
    )
    fatrop_options: dict[str, IpoptValue] = Field(
        default_factory=dict, description='Extra fatrop options, e.g. {"mu_init": 0.01}.'
    )
    initial_guesses: list[InitialGuess] = Field(
        default_factory=_one_start,
        min_length=1,
        max_length=4,
        description="Multi-start: the primary solver runs from each input profile (mid, upper, "
        "lower: a constant input; lower_then_upper: one switch a quarter in) and "
        "the lowest cost wins.",
    )

    @field_validator("initial_guesses")
    @classmethod
    def _distinct_guesses(cls, guesses):
        if len(set(guesses)) != len(guesses):
            raise ValueError(f"initial_guesses: each start at most once, got {guesses}")
        return guesses

    @field_validator("ipopt_options", "fatrop_options", mode="before")
    @classmethod
    def _finite_ipopt_values(cls, options, info: ValidationInfo):
        # One clear error per option, before the int | float | str union words it three ways.
        if not isinstance(options, dict):
            return options
        for name, value in options.items():
            if isinstance(value, bool):
                raise ValueError(f"{info.field_name}.{name}: the solver takes 'yes' / 'no', not a boolean ({value!r})")
            non_finite = (isinstance(value, float) and not math.isfinite(value)) or (
                isinstance(value, str) and value.strip().lower().lstrip("+-") in _NON_FINITE_WORDS
            )
            if non_finite:
                raise ValueError(f"{info.field_name}.{name}: not a finite number, got {value!r}")
        return options

    @field_validator("model")
    @classmethod
    def _model_loads(cls, name: str, info: ValidationInfo) -> str:
        # A model named by the user is loaded (and a wrong plant refused) here, so the
        # error names the model field; a stored name is data and loads nothing.
        if not (info.context or {}).get("stored"):
            trust_model(name)
            get_model(name)
        return name

    @model_validator(mode="after")
    def _check_against_model(self, info: ValidationInfo) -> CampaignSpec:
        if (info.context or {}).get("stored"):
            # Opening a store must neither import code it names nor fail on a model this
            # process lacks: its data stays readable, and what needs the model says so.
            try:
                plant = get_model(self.model)
            except ModelNotAvailable:
                return self
        else:
            trust_model(self.model)  # the user named it (a config, a flag, code)
            plant = get_model(self.model)
        if self.w_sigma is not None and len(self.w_sigma) != plant.n_w:
            raise ValueError(
                f"w_sigma: model {plant.name!r} has {plant.n_w} parameters "
                f"{list(plant.param_names)}, got {len(self.w_sigma)} values"
            )
        return self

    @classmethod
    def from_stored_json(cls, text: str) -> CampaignSpec:
        """A campaign config read from a store (or any data): names no code to import.
        A relabel campaign's config comes back as a :class:`RelabelCampaignSpec`."""
        if cls is CampaignSpec and "relabel" in json.loads(text):
            return RelabelCampaignSpec.model_validate_json(text, context=STORED)
        return cls.model_validate_json(text, context=STORED)

    @property
    def relabelling(self) -> RelabelSpec | None:
        """The relabel this campaign is, or None for a plain campaign."""
        return None

    @property
    def plant(self) -> PlantModel:
        return get_model(self.model)

    @property
    def is_resolved(self) -> bool:
        return None not in (self.horizon, self.dt, self.substeps, self.w_sigma)

    @property
    def grid(self) -> CampaignGrid:
        """The campaign's grid and dispersion, the model's defaults filled in (a stored,
        resolved config needs no model for it)."""
        if self.horizon is not None and self.dt is not None and self.substeps is not None and self.w_sigma is not None:
            return CampaignGrid(self.horizon, self.dt, self.substeps, tuple(self.w_sigma))
        plant = self.plant
        return CampaignGrid(
            horizon=plant.horizon if self.horizon is None else self.horizon,
            dt=plant.dt if self.dt is None else self.dt,
            substeps=plant.substeps if self.substeps is None else self.substeps,
            w_sigma=tuple(plant.w_sigma if self.w_sigma is None else self.w_sigma),
        )

    def resolved(self) -> CampaignSpec:
        """The same campaign with every model default written out."""
        if self.is_resolved:
            return self  # a stored config: no need for the model to read it
        grid = self.grid
        return self.model_copy(
            update={"horizon": grid.horizon, "dt": grid.dt, "substeps": grid.substeps, "w_sigma": list(grid.w_sigma)}
        )

    def draw_ids(self, scenario_ids) -> np.ndarray:
        """The sampling stream of each scenario: its id, or for a relabel its cloud scenario."""
        ids = np.asarray(scenario_ids, dtype=np.int64)
        relabel = self.relabelling
        return ids if relabel is None else ids // len(relabel.switch_times)

    def switch_time(self, scenario_ids) -> np.ndarray:
        """A relabel's switch time k per scenario (0 for an ordinary campaign: nothing fixed)."""
        ids = np.asarray(scenario_ids, dtype=np.int64)
        if self.relabelling is None:
            return np.zeros_like(ids)
        times = np.asarray(self.relabelling.switch_times, dtype=np.int64)
        return times[ids % len(times)]

    def to_json(self) -> str:
        return json.dumps(self.resolved().model_dump(mode="json"), sort_keys=True)


class RelabelCampaignSpec(CampaignSpec):
    """A campaign of relabels (:class:`RelabelSpec`): the aggregate flow's on-policy data."""

    relabel: RelabelSpec = Field(description="The closed loop whose visited states are relabelled.")

    @property
    def relabelling(self) -> RelabelSpec:
        return self.relabel

    @model_validator(mode="after")
    def _check_relabel_rows(self) -> RelabelCampaignSpec:
        relabel = self.relabel
        if self.n_scenarios != relabel.cloud_size * len(relabel.switch_times):
            raise ValueError(
                f"n_scenarios: a relabel campaign has cloud_size x len(switch_times) = "
                f"{relabel.cloud_size * len(relabel.switch_times)} scenarios, got {self.n_scenarios}"
            )
        horizon = self.horizon if self.horizon is not None else self.plant.horizon
        if relabel.switch_times[-1] >= horizon:
            raise ValueError(
                f"relabel.switch_times: each must be in [1, N - 1 = {horizon - 1}], got {relabel.switch_times[-1]}"
            )
        return self
