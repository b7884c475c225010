"""The exported controller of a ``module:attr`` plant (issue 27, item 1): it records how
to find its plant and the SHA-256 of the plant's file, and loads only when the caller
names the plant and the file is unchanged; docs/plants.md's example, run as written."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import plants.model
from learning.export import OutputFeedback, export_controller, load_controller
from learning.learners import fit_controller
from plants.model import TRUSTED_MODELS_ENV, get_model, trust_model

ROOT = Path(__file__).resolve().parents[2]
PLANT_MODULE = """from dataclasses import replace

from plants.models.van_der_pol import VAN_DER_POL

MY_PLANT = replace(VAN_DER_POL, name="{name}")
"""


@pytest.fixture
def module_plant(tmp_path, monkeypatch):
    """A plant of a user's own module, imported because the test names it; afterwards,
    this process trusts nothing (as a fresh one)."""
    name = f"loader_plant_{os.getpid()}_{tmp_path.name}".replace("-", "_")
    (tmp_path / f"{name}.py").write_text(PLANT_MODULE.format(name=name))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(plants.model, "_TRUSTED", set())
    monkeypatch.delenv(TRUSTED_MODELS_ENV, raising=False)
    source = f"{name}:MY_PLANT"
    trust_model(source)
    plant = get_model(source)
    monkeypatch.setattr(plants.model, "_TRUSTED", set())
    monkeypatch.delenv(TRUSTED_MODELS_ENV)
    return source, plant, tmp_path / f"{name}.py"


def _export(plant, directory):
    rng = np.random.default_rng(0)
    windows = rng.uniform(-2, 2, size=(120, 3))
    controller = fit_controller(
        windows,
        np.clip(-windows[:, :1], -1, 1),
        np.arange(120) // 10,
        M=2,
        learner="rf_regressor",
        input_lower=plant.input_lower,
        input_upper=plant.input_upper,
        evaluate_splits=False,
        n_jobs=1,
    )
    return export_controller(replace(controller, model_name=plant.name), directory, output_names=["position"], dt=0.1)


def test_a_module_plant_loads_only_when_named_and_unchanged(module_plant, tmp_path, monkeypatch):
    source, plant, path = module_plant
    directory = _export(plant, tmp_path / "ctl")
    description = json.loads((directory / "controller.json").read_text())
    assert description["model"] == plant.name and description["model_source"] == source
    assert re.fullmatch("[0-9a-f]{64}", description["model_sha256"])
    with pytest.raises(
        ValueError, match=rf"^model_source: .*trust_plant='{source}'\) or list it in {TRUSTED_MODELS_ENV}$"
    ):
        load_controller(directory)
    loaded = load_controller(directory, trust_plant=source)
    assert np.isfinite(OutputFeedback(loaded).step(0.3)).all()
    monkeypatch.setattr(plants.model, "_TRUSTED", set())
    monkeypatch.setenv(TRUSTED_MODELS_ENV, source)
    load_controller(directory)  # the trust variable names it too
    path.write_text(path.read_text() + "# changed after export\n")
    with pytest.raises(ValueError, match=r"^model_sha256: .* not .* as at export; re-export"):
        load_controller(directory, trust_plant=source)


def _doc_blocks() -> dict[str, str]:
    text = (ROOT / "docs" / "plants.md").read_text()
    return dict(
        re.findall(r"<!-- run by tests/learning/test_module_plant.py: (\w+) -->\n```python\n(.*?)```", text, re.S)
    )


@pytest.mark.slow
def test_the_plants_doc_example_exports_and_loads_in_a_fresh_process(tmp_path):
    blocks = _doc_blocks()
    assert set(blocks) == {"export", "load"}
    env = {**os.environ, "PYTHONPATH": str(ROOT / "examples")}
    env.pop(TRUSTED_MODELS_ENV, None)

    def run(code: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)

    assert run(blocks["export"]).returncode == 0
    loaded = run(blocks["load"])
    assert loaded.returncode == 0, loaded.stderr
    assert loaded.stdout.split()[-1] == "1"  # one bad reading, held and counted
    refused = run("from learning.export import load_controller; load_controller('tanks-controller')")
    assert refused.returncode == 1
    assert "trust_plant='my_plant:TWO_TANKS'" in refused.stderr.strip().splitlines()[-1]
