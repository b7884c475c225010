import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier

from closed_loop.metrics import closed_loop_metrics
from closed_loop.simulation import simulate_closed_loop
from plants.model import get_model
from storage.results import assemble, cell_key, load_cell, save_cell
from storage.store import TrajectoryStore
from storage.training import derive_training_set
from tasks.sweeping import run_cell

CELL = {"M": 2, "m": 6, "n_q": 12, "learner": "rf_classifier", "seed": 3}


def test_a_cell_equals_a_direct_computation_and_solves_nothing(validation_stores):
    record = run_cell(validation_stores["train"], validation_stores["ideal"], validation_stores["nominal"], CELL)
    assert record["metrics"]["solves_during_cell"] == 0

    # The same cell, written out by hand from the paper's recipe.
    plant = get_model("van_der_pol")
    bins = plant.input_bins
    train = TrajectoryStore(validation_stores["train"]).dataset().load()
    nominal = TrajectoryStore(validation_stores["nominal"]).dataset().load()
    ideal = TrajectoryStore(validation_stores["ideal"]).dataset().load()

    def forest(ds, scenarios=None):
        data = derive_training_set(ds, 2, 6, bins=bins, scenarios=scenarios)
        model = RandomForestClassifier(max_leaf_nodes=500, random_state=3, n_jobs=1)
        model.fit(data.features, data.targets)
        return lambda windows: bins.input_of(model.predict(windows))[:, None]

    learned = forest(train, scenarios=train["scenario"].values[:12])
    nominal_controller = forest(nominal)
    x0, w = ideal["x0"].values, ideal["w"].values
    j_learned = simulate_closed_loop(plant, learned, x0, w, M=2, horizon=20).cost
    j_nominal = simulate_closed_loop(plant, nominal_controller, x0, w, M=2, horizon=20).cost
    np.testing.assert_allclose(record["J_learned"], j_learned)
    np.testing.assert_allclose(record["J_nominal"], j_nominal)
    np.testing.assert_allclose(record["J_ideal"], ideal["cost"].values)
    expected = closed_loop_metrics(ideal["cost"].values, j_nominal, j_learned, seed=3)
    assert record["metrics"]["recovered_advantage"] == pytest.approx(expected.recovered_advantage)
    assert record["metrics"]["gain_ideal"] == pytest.approx(expected.gain_ideal)
    assert record["metrics"]["n_samples"] == 12 * 6
    assert 0.0 <= record["metrics"]["test_accuracy"] <= 1.0


def test_records_assemble_into_the_results_dataset(tmp_path, validation_stores):
    records = []
    for m in (3, 6):
        cell = {**CELL, "m": m}
        record = run_cell(validation_stores["train"], validation_stores["ideal"], validation_stores["nominal"], cell)
        key = cell_key({"stores": "x"}, cell)
        save_cell(tmp_path, key, record)
        assert load_cell(tmp_path, key) == record
        records.append(record)
    ds = assemble(records)
    assert ds["recovered_advantage"].dims == ("M", "m", "n_q", "learner", "seed")
    assert list(ds["m"].values) == [3, 6]
    assert ds["J_learned"].dims[-1] == "validation_scenario"
    value = ds["recovered_advantage"].sel(M=2, m=6, n_q=12, learner="rf_classifier", seed=3).item()
    assert value == pytest.approx(records[1]["metrics"]["recovered_advantage"])


def test_the_past_inputs_variant_equals_a_direct_computation(validation_stores):
    """The past-inputs learner, written out by hand: windows of y followed by the M inputs
    applied before k, for training (both forests) and in closed loop."""
    cell = {**CELL, "learner": "rf_classifier_past_inputs"}
    record = run_cell(validation_stores["train"], validation_stores["ideal"], validation_stores["nominal"], cell)
    assert record["metrics"]["solves_during_cell"] == 0

    plant = get_model("van_der_pol")
    bins = plant.input_bins
    train = TrajectoryStore(validation_stores["train"]).dataset().load()
    nominal = TrajectoryStore(validation_stores["nominal"]).dataset().load()
    ideal = TrajectoryStore(validation_stores["ideal"]).dataset().load()

    def forest(ds, scenarios=None):
        data = derive_training_set(ds, 2, 6, bins=bins, scenarios=scenarios, past_inputs=True)
        assert data.features.shape[1] == (2 + 1) * 1 + 2 * 1  # 3 outputs, then 2 past inputs
        model = RandomForestClassifier(max_leaf_nodes=500, random_state=3, n_jobs=1)
        model.fit(data.features, data.targets)
        return lambda features: bins.input_of(model.predict(features))[:, None]

    x0, w = ideal["x0"].values, ideal["w"].values
    j_learned = simulate_closed_loop(
        plant, forest(train, train["scenario"].values[:12]), x0, w, M=2, horizon=20, past_inputs=True
    ).cost
    j_nominal = simulate_closed_loop(plant, forest(nominal), x0, w, M=2, horizon=20, past_inputs=True).cost
    np.testing.assert_allclose(record["J_learned"], j_learned)
    np.testing.assert_allclose(record["J_nominal"], j_nominal)
    expected = closed_loop_metrics(ideal["cost"].values, j_nominal, j_learned, seed=3)
    assert record["metrics"]["recovered_advantage"] == pytest.approx(expected.recovered_advantage)
    assert record["metrics"]["n_samples"] == 12 * 6


def test_held_out_and_split_scores_change_only_the_accuracies(validation_stores):
    stores = (validation_stores["train"], validation_stores["ideal"], validation_stores["nominal"])
    held_out = run_cell(*stores, CELL)
    splits = run_cell(*stores, CELL, scores="splits")
    assert held_out["score_estimates"] == {"by_sample": "out of bag", "by_scenario": "validation campaign"}
    assert splits["score_estimates"] == {"by_sample": "33 % split", "by_scenario": "33 % split"}
    for key in ("J_ideal", "J_nominal", "J_learned"):
        assert held_out[key] == splits[key]
    accuracies = {"test_accuracy", "train_accuracy", "test_accuracy_by_sample", "train_accuracy_by_sample"}
    for name, value in held_out["metrics"].items():
        if name not in accuracies:
            assert value == splits["metrics"][name], name
    # By scenario: the controller on the ideal campaign's own (M, m) samples.
    ideal = TrajectoryStore(validation_stores["ideal"]).dataset().load()
    samples = derive_training_set(ideal, CELL["M"], CELL["m"])
    confusion = np.asarray(held_out["confusion"]["by_scenario"]["test"])
    assert confusion.sum() == len(samples)
    assert held_out["metrics"]["test_accuracy"] == pytest.approx(np.trace(confusion) / confusion.sum())


@pytest.mark.slow
def test_the_sweep_cell_benchmark_runs_in_smoke_mode():
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "sweep_cell.py"
    done = subprocess.run([sys.executable, str(script), "--smoke"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.strip().splitlines()
    assert "closed-loop costs and all metrics identical: True" in lines
    assert any("identical to the baseline's: True" in line for line in lines)
    assert lines[-1].startswith("speed ratio (baseline / candidate): ")
