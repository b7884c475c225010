"""The certify flow end to end on a tiny van der Pol campaign: fresh scenarios solved as
stores like any other, the exported controller, the nominal replay and the CE output NMPC
in closed loop, the certificate written, and a rerun reusing the stores and the records."""

import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from closed_loop.baselines import REPLAY
from closed_loop.certification import samples_needed, scores
from flows.certify import certify
from flows.certify_config import CERTIFY_SEED, CertifyConfig
from plants.model import get_model
from storage.store import TrajectoryStore
from tasks.baselines import fit_feedbacks
from tasks.certify import CERTIFICATE_MD, controller_digest, controller_name

EPSILON, DELTA, GAP = 0.3, 0.1, 0.5  # 7 scenarios


@pytest.fixture(scope="module")
def exported(validation_stores, tmp_path_factory):
    """The deployable policy (an EKF's estimate, then a forest) fitted on the small campaign."""
    manifest = fit_feedbacks(
        validation_stores["train"],
        validation_stores["nominal"],
        str(tmp_path_factory.mktemp("controllers")),
        M=2,
        m=8,
        learner=get_model("van_der_pol").learner,
        seed=0,
        design={},
    )
    return next(entry["path"] for entry in manifest["feedbacks"] if entry["role"] == "deployable")


@pytest.fixture(scope="module")
def certified(prefect_server, exported, tmp_path_factory):
    config = CertifyConfig(
        controller=exported,
        out=str(tmp_path_factory.mktemp("certify")),
        epsilon=EPSILON,
        delta=DELTA,
        gap=GAP,
        nmpc_scenarios=3,
        every=5,
        chunk_size=4,
        workers=1,  # one worker builds the CE NMPC's NLPs once
    )
    return config, certify(config)


@pytest.mark.slow
def test_the_certificate_names_its_controller_law_and_every_controller(certified, exported):
    config, summary = certified
    document = json.loads(Path(summary["certificate"]).read_text())
    n = samples_needed(EPSILON, DELTA)
    assert n == 7 and document["n_scenarios"] == n
    assert (document["epsilon"], document["delta"], document["gap"]) == (EPSILON, DELTA, GAP)
    assert document["controller"]["sha256"] == controller_digest(exported)
    assert document["plant"] == "van_der_pol" and document["sampling_law"]["seed"] == CERTIFY_SEED
    names = [c["controller"] for c in document["controllers"]]
    assert names == [controller_name(exported), REPLAY, "CE output NMPC (K=5)"]
    assert [c["n_scenarios"] for c in document["controllers"]] == [n, n, 3]
    assert document["failures"] == document["controllers"][0]["failures"]
    assert document["statement"].startswith(f"with confidence 1 - {DELTA:g}, P(gap <= {GAP:g} and bounds held)")
    ideal = TrajectoryStore(document["stores"]["ideal"]).spec
    assert (ideal.seed, ideal.n_scenarios, ideal.nominal_w) == (CERTIFY_SEED, n, False)
    assert TrajectoryStore(document["stores"]["nominal"]).spec.nominal_w
    assert "| nominal replay | 7 |" in (Path(config.out) / CERTIFICATE_MD).read_text()


@pytest.mark.slow
def test_the_failures_are_those_of_the_recorded_loops(certified):
    config, summary = certified
    records = [json.loads(p.read_text()) for p in sorted((Path(config.out) / "chunks").glob("*.json"))]
    for certificate in summary["controllers"]:
        name = certificate["controller"]
        mine = [r for r in records if name in r["cost"]]
        score = scores(
            np.concatenate([r["cost"][name] for r in mine]),
            np.concatenate([r["J_ideal"] for r in mine]),
            np.concatenate([r["bounds_held"][name] for r in mine]),
        )
        assert certificate["failures"] == int(np.sum(score > GAP))
        assert certificate["certified"] == (certificate["failures"] <= certificate["allowed_failures"])


@pytest.mark.slow
def test_a_rerun_reuses_the_stores_and_the_records(certified):
    config, first = certified
    again = certify(config)
    assert again["computed"] == 0 and again["chunks"] == first["chunks"]
    drop = ("seconds", "computed")
    assert {k: v for k, v in again.items() if k not in drop} == {k: v for k, v in first.items() if k not in drop}


def test_a_seed_of_training_or_validation_is_refused(exported, tmp_path):
    for seed in (1_000_001, 1):  # the validation cloud's; the controller's own training campaign's
        with pytest.raises(ValidationError, match="seed: "):
            CertifyConfig(controller=exported, out=str(tmp_path), seed=seed)


@pytest.mark.parametrize(("field", "value"), [("epsilon", 1.0), ("delta", 0.0), ("gap", -0.1), ("failures", -1)])
def test_bad_levels_are_refused_naming_the_field(exported, tmp_path, field, value):
    with pytest.raises(ValidationError, match=field):
        CertifyConfig(controller=exported, out=str(tmp_path), **{field: value})


def test_a_directory_without_a_controller_is_refused(tmp_path):
    with pytest.raises(ValidationError, match="controller.json"):
        CertifyConfig(controller=str(tmp_path), out=str(tmp_path / "out"))
