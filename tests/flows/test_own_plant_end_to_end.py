"""Issue 27: a plant of the user's own, written outside the repo and named ``module:attr``,
run through ``mpc-factory reproduce``; its exported deployable controller loaded and
stepped in a fresh process, as a user would."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap

import pytest

from tests.flows.conftest import isolate_plants
from tests.flows.test_cli_own_plant import OWN, write_own_plant

STEP_BY_HAND = """
import json, sys
import numpy as np
{register}
from learning.export import OutputFeedback, load_controller

controller = load_controller(sys.argv[1]{trust})
runtime = OutputFeedback(controller)
u = [runtime.step(np.zeros(len(controller.output_names))).tolist() for _ in range(5)]
print(json.dumps(u))
"""


def _without_trust() -> dict:
    import os

    from plants.model import MODEL_PATHS_ENV, TRUSTED_MODELS_ENV

    return {k: v for k, v in os.environ.items() if k not in (TRUSTED_MODELS_ENV, MODEL_PATHS_ENV)}


def _run_in_a_fresh_process(directory, plant_code, register: str = "", trust: str = ""):
    code = textwrap.dedent(STEP_BY_HAND).format(register=register, trust=trust)
    return subprocess.run(
        [sys.executable, "-c", code, str(directory)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=plant_code,
        # Nothing trusted beforehand: only what this process names.
        env={**_without_trust(), "PYTHONPATH": str(plant_code)},
    )


def _step_in_a_fresh_process(directory, plant_code, register: str = "", trust: str = "") -> list:
    done = _run_in_a_fresh_process(directory, plant_code, register=register, trust=trust)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def reproduced(prefect_server, tmp_path_factory):
    """One reproduce of the user's plant for both tests of this module (each reads what it
    wrote, in fresh processes); the plant's registry and trust isolation last the module."""
    from typer.testing import CliRunner

    from flows.cli import app

    tmp_path = tmp_path_factory.mktemp("own-plant")
    with pytest.MonkeyPatch.context() as monkeypatch:
        isolate_plants(monkeypatch)
        plant_code = write_own_plant(tmp_path)
        monkeypatch.syspath_prepend(str(plant_code))
        out = tmp_path / "repro"
        sizes = tmp_path / "sizes.yaml"
        sizes.write_text("horizon: 20\nM: 2\nm_values: [4, 8]\n")
        args = ["reproduce", "--model", OWN, "--out", str(out), "--config", str(sizes)]
        args += ["--n-q", "8", "--n-v", "4", "--workers", "2"]
        result = CliRunner().invoke(app, args, catch_exceptions=False)
        assert result.exit_code == 0, result.output
        assert "deployable controller (" in " ".join(result.output.split())  # rich wraps at 80 columns
        # Live progress of the stages with units of their own, as the campaigns' chunks.
        assert re.search(r"^sweep cells: (\d+)/\1 cells \(0 failed\)", result.output, re.MULTILINE), result.output
        yield out / "controllers" / "deployable", plant_code


@pytest.mark.slow
def test_a_module_attr_plant_reproduces_and_its_controller_steps_in_a_fresh_process(reproduced):
    directory, plant_code = reproduced
    report = (directory.parents[1] / "report.md").read_text()
    assert report.startswith("# Alamir's heuristic on own_oscillator:PLANT")
    # Registering the plant by hand is not naming it: the loader refuses, in one line that says how.
    register = "import own_oscillator\nfrom plants.model import register_model\nregister_model(own_oscillator.PLANT)"
    refused = _run_in_a_fresh_process(directory, plant_code, register=register)
    assert refused.returncode != 0
    last = refused.stderr.strip().splitlines()[-1]
    assert "ControllerRefused" in last and "trust_plant='own_oscillator:PLANT'" in last, last


@pytest.mark.slow
def test_the_controller_loads_when_the_caller_names_its_plant(reproduced):
    directory, plant_code = reproduced
    applied = _step_in_a_fresh_process(directory, plant_code, trust=', trust_plant="own_oscillator:PLANT"')
    assert len(applied) == 5
