"""Issue 27 point 5: a bang-bang plant with two inputs and per-input classes, written
outside the repo and named ``module:attr``, through ``mpc-factory reproduce
--deployable-classes``: the sweep's per-input classifier, the deployable controller
snapped to the classes, the exported dashboard, and both exported controllers loaded and
stepped in a fresh process."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest
from typer.testing import CliRunner

from flows.cli import app
from plants.model import MODEL_PATHS_ENV, TRUSTED_MODELS_ENV

BANG_BANG = "two_pumps:PLANT"
#: The class values of each input: the CSTR's bounds.
VALUES = ({5.0, 100.0}, {-8.5, 0.0})

PLANT_MODULE = """
import dataclasses

from plants.labels import InputBins, PerInputBins
from plants.models.cstr import CSTR

# Feed F and cooling Q each at one of their bounds: four classes, one per combination.
PLANT = dataclasses.replace(
    CSTR,
    name="two_pumps",
    input_bins=PerInputBins((InputBins((52.5,), (5.0, 100.0)), InputBins((-4.25,), (-8.5, 0.0)))),
)  # its learner follows: the paper's forest classifier, over the four classes
"""

STEP_BY_HAND = """
import json, sys
import numpy as np
from learning.export import OutputFeedback, load_controller

readings = [[130.0, 125.0], [131.0, 125.5], [132.0, 126.0], [132.5, 126.2], [133.0, 126.5], [133.2, 126.6]]
stepped = {}
for directory in sys.argv[1:]:
    controller = load_controller(directory, trust_plant="two_pumps:PLANT")
    runtime = OutputFeedback(controller)
    stepped[directory] = [runtime.step(np.array(y)).tolist() for y in readings]
print(json.dumps(stepped))
"""


@pytest.fixture
def reproduced(tmp_path, monkeypatch, prefect_server, isolated_plants):
    source = tmp_path / "plant_code"
    source.mkdir()
    (source / "two_pumps.py").write_text(textwrap.dedent(PLANT_MODULE))
    monkeypatch.syspath_prepend(str(source))
    out = tmp_path / "repro"
    sizes = tmp_path / "sizes.yaml"
    sizes.write_text("horizon: 20\nM: 2\nm_values: [4, 8]\n")
    args = ["reproduce", "--model", BANG_BANG, "--out", str(out), "--config", str(sizes)]
    args += ["--n-q", "8", "--n-v", "4", "--workers", "2", "--deployable-classes"]
    result = CliRunner().invoke(app, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return out, source


@pytest.mark.slow
def test_a_two_input_bang_bang_plant_runs_through_everything(reproduced):
    out, plant_code = reproduced
    report = (out / "report.md").read_text()
    assert report.startswith("# Alamir's heuristic on two_pumps:PLANT"), report[:200]
    assert "## The deployable output feedback" in report
    assert "The deployable output feedback" in (out / "report.html").read_text()  # the exported dashboard
    window, deployable = out / "controllers" / "m8", out / "controllers" / "deployable"
    window_description = json.loads((window / "controller.json").read_text())
    assert window_description["target_kind"] == "classes" and window_description["model"] == "two_pumps"
    done = subprocess.run(
        [sys.executable, "-c", STEP_BY_HAND, str(window), str(deployable)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=plant_code,
        env={
            **{k: v for k, v in __import__("os").environ.items() if k not in (TRUSTED_MODELS_ENV, MODEL_PATHS_ENV)},
            "PYTHONPATH": str(plant_code),
        },
    )
    assert done.returncode == 0, done.stderr[-2000:]
    stepped = json.loads(done.stdout.strip().splitlines()[-1])
    # The per-input classifier applies one of each input's class values at every step.
    for u in stepped[str(window)]:
        assert len(u) == 2 and u[0] in VALUES[0] and u[1] in VALUES[1], u
    # --deployable-classes: the deployable policy's regressed inputs snapped to each input's classes.
    for u in stepped[str(deployable)]:
        assert len(u) == 2 and u[0] in VALUES[0] and u[1] in VALUES[1], u
    assert "The C library was not built: its inputs snap to the plant's classes" in report
