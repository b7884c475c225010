"""The certify flow's config, apart from the flow: the CLI builds its options' help from it
without importing Prefect, Dask or the learners (tests/flows/test_cli_startup.py)."""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import ConfigDict, Field, field_validator, model_validator

from flows.config import ClusterOptions
from optimal_control.campaign import CampaignSpec

#: The seeds of reproduce's training and validation campaigns (flows.reproduce uses these).
TRAIN_SEED, VALIDATION_SEED = 1, 1_000_001

#: The seed of the certificate's scenarios: the clouds of docs/deployable.md are seeds 1
#: (training), 1 000 001 (validation), 2 000 001 (selection) and 3 000 001 (held-out).
CERTIFY_SEED = 4_000_001
USED_SEEDS = {TRAIN_SEED: "training", VALIDATION_SEED: "validation", 2_000_001: "selection", 3_000_001: "held-out"}


class CertifyConfig(ClusterOptions):
    """The controller to certify, the certificate's ε, δ and γ, and how to run it."""

    model_config = ConfigDict(extra="forbid")

    controller: str = Field(..., min_length=1, description="Exported controller directory (controller.json, ...).")
    out: str = Field("runs/certify", min_length=1, description="Directory of the stores, records and certificate.")
    epsilon: float = Field(0.05, gt=0, lt=1, description="Risk: the certified failure probability.")
    delta: float = Field(1e-3, gt=0, lt=1, description="Confidence 1 - delta of the certificate.")
    gap: float = Field(0.10, ge=0, description="Performance level: a loop succeeds when (J - J*) / |J*| <= gap.")
    failures: int = Field(0, ge=0, description="Failures the sample size allows (binomial tail).")
    n_scenarios: int | None = Field(
        None,
        ge=1,
        description="Scenarios to run (the inverse question: the smallest gap they certify); "
        "empty: the number epsilon, delta and failures need.",
    )
    seed: int = Field(CERTIFY_SEED, ge=0, description="Seed of the fresh scenarios; not a training or validation one.")
    horizon: int | None = Field(None, ge=1, description="Horizon N; empty: the controller's training campaign's.")
    nmpc_scenarios: int | None = Field(
        None, ge=0, description="CE output NMPC on the first n scenarios only (it solves on line); empty: all."
    )
    every: int = Field(10, ge=1, description="K: steps between the CE NMPC's re-solves (and estimates).")
    sigma_y: float = Field(1e-3, gt=0, description="Output noise (std) the CE NMPC's estimator assumes.")
    chunk_size: int = Field(5, ge=1, le=100_000, description="Scenarios per solve chunk and per closed-loop task.")

    @field_validator("controller")
    @classmethod
    def _is_exported(cls, directory: str) -> str:
        if not (Path(directory) / "controller.json").is_file():
            raise ValueError("must be an exported controller's directory (with controller.json)")
        return directory

    @model_validator(mode="after")
    def _seed_is_fresh(self) -> CertifyConfig:
        used = dict(USED_SEEDS)
        training = training_spec(self.controller)
        if training is not None:
            used[training.seed] = "this controller's training"
        if self.seed in used:
            raise ValueError(f"seed: {self.seed} is the {used[self.seed]} campaign's; certify on fresh scenarios")
        return self


def training_spec(controller: str) -> CampaignSpec | None:
    """The controller's training campaign, if its store is still readable."""
    url = json.loads((Path(controller) / "controller.json").read_text()).get("training", {}).get("store")
    from storage.store import TrajectoryStore

    try:
        return TrajectoryStore(url).spec if url else None
    except (OSError, ValueError, KeyError):
        return None
