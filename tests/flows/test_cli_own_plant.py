"""A plant of the user's own, named ``module:attr``, in the commands that read what exists:
``models --model``, ``info --model``, ``check --model`` (which then runs every model check)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
from typer.testing import CliRunner

import plants.model
from flows.cli import app
from plants.model import TRUSTED_MODELS_ENV

OWN = "own_oscillator:PLANT"


@pytest.fixture
def own_plant(tmp_path, monkeypatch, isolated_plants):
    """A module outside the repo defining a plant (the Van der Pol oscillator renamed),
    importable from its directory; the registry and the trust list restored afterwards."""
    monkeypatch.syspath_prepend(str(write_own_plant(tmp_path)))
    return OWN


def write_own_plant(directory) -> Path:
    """``directory/plant_code/own_oscillator.py``, the module that defines OWN; returns its directory."""
    source = directory / "plant_code"
    source.mkdir()
    (source / "own_oscillator.py").write_text(
        textwrap.dedent(
            """
            import dataclasses

            from plants.models.van_der_pol import VAN_DER_POL

            PLANT = dataclasses.replace(VAN_DER_POL, name="own_oscillator", horizon=12)
            """
        )
    )
    return source


def _run(*args: str):
    return CliRunner().invoke(app, list(args), catch_exceptions=False)


def test_models_lists_a_plant_named_with_model(own_plant):
    plain = _run("models")
    assert plain.exit_code == 0 and own_plant not in plain.output
    named = _run("models", "--model", own_plant)
    assert named.exit_code == 0, named.output
    assert own_plant in named.output and "van_der_pol" in named.output


def test_models_refuses_a_missing_module_in_one_line(own_plant):
    result = _run("models", "--model", "no_such_module:PLANT")
    assert result.exit_code == 2
    assert "cannot load 'no_such_module:PLANT'" in result.output


def test_check_and_info_run_the_model_checks_of_a_named_plant(own_plant, tmp_path, monkeypatch):
    store = str(tmp_path / "own.zarr")
    solved = _run("solve-local", "--store", store, "--model", own_plant, "--n-scenarios", "2", "--chunk-size", "2")
    assert solved.exit_code == 0, solved.output
    plants.model._IMPORTED.clear()  # a fresh process: the store alone names the plant
    plants.model._TRUSTED.clear()
    plants.model._REGISTRY.pop("own_oscillator", None)
    monkeypatch.setenv(TRUSTED_MODELS_ENV, "")

    unnamed = _run("check", store, "--sample", "1")
    assert "model checks skipped" in unnamed.output and "re-simulated" not in unnamed.output
    info = _run("info", store)
    assert f"--model {own_plant} loads it" in info.output

    named = _run("check", store, "--sample", "1", "--model", own_plant)
    assert named.exit_code == 0, named.output
    assert "re-simulated 1 solved scenarios" in named.output and "model checks skipped" not in named.output
    assert "not loaded" not in _run("info", store, "--model", own_plant).output
