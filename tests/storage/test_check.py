"""``mpc-factory check``: a good store passes; each kind of damage is found and named."""

import shutil

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from flows.cli import app
from storage import schema
from storage.integrity import check_store, resimulate
from tests.storage.conftest import tree_digest


@pytest.fixture
def copy_of(solved_store, tmp_path):
    """A private copy of the session's solved store (10 scenarios, chunks 4 + 4 + 2)."""
    path = tmp_path / "copy.zarr"
    shutil.copytree(solved_store.url, path)
    return path


def _check(path):
    result = CliRunner().invoke(app, ["check", str(path), "--sample", "4"], env={"COLUMNS": "300"})
    return result.exit_code, result.output


def test_a_good_store_passes_and_its_trajectories_match_radau(solved_store):
    before = tree_digest(solved_store.url)
    report = check_store(solved_store.url, sample=4)
    assert report.ok, report.findings
    assert report.counts["pending"] == 0 and report.pending_chunks == [] == report.partial_chunks
    assert len(report.resimulated) == 4
    # RK4 with the model's proven substeps against Radau at rtol 1e-10.
    assert max(r.state_error for r in report.resimulated) < 1e-5
    assert max(r.cost_error for r in report.resimulated) < 1e-5
    code, output = _check(solved_store.url)
    assert code == 0 and "OK" in output and "re-simulated 4 solved scenarios" in output
    assert tree_digest(solved_store.url) == before  # a check writes nothing


def test_the_reference_integrator_is_independent_of_the_stored_data(solved_store):
    """Radau from the stored x0 and u alone reproduces the stored trajectory; a changed
    input changes it (so agreement is evidence, not an identity)."""
    ds = solved_store.dataset().load()
    plant = solved_store.spec.plant
    x, cost = resimulate(plant, ds["x0"].values[0], ds["u"].values[0, :-1], ds["w"].values[0], 0.1)
    np.testing.assert_allclose(x, ds["x"].values[0], atol=1e-5)
    assert cost == pytest.approx(float(ds["cost"].values[0]), rel=1e-5)
    u = ds["u"].values[0, :-1].copy()
    u[5] += 0.5
    moved, _ = resimulate(plant, ds["x0"].values[0], u, ds["w"].values[0], 0.1)
    assert np.max(np.abs(moved - ds["x"].values[0])) > 1e-3


def test_a_corrupted_chunk_file_is_named(copy_of):
    chunk_file = copy_of / "x" / "c" / "1" / "0" / "0"
    chunk_file.write_bytes(b"\x00garbage" + chunk_file.read_bytes()[9:40])
    report = check_store(str(copy_of), sample=4)
    assert not report.ok
    assert any(
        f.what == "unreadable chunk" and f.detail.startswith("x, chunk 1 (scenarios 4..7)") for f in report.findings
    ), report.findings
    code, output = _check(copy_of)
    assert code == 1 and "unreadable chunk: x, chunk 1" in output


def test_a_nan_in_a_solved_scenario_is_found(copy_of):
    group = zarr.open_group(str(copy_of), mode="r+")
    assert group["status"][6] in schema.SOLVED_CODES
    group["x"][6, 5, 0] = np.nan
    report = check_store(str(copy_of), sample=4)
    errors = {f.what: f.detail for f in report.findings if f.severity == "error"}
    assert set(errors) == {"non-finite solved data"}
    assert errors["non-finite solved data"].endswith("solved scenarios 6")
    code, output = _check(copy_of)
    assert code == 1 and "NaN or inf" in output


def test_a_status_flipped_to_solved_without_data_is_found(tmp_path, small_spec):
    from storage.store import TrajectoryStore
    from tasks.solving import solve_chunk

    url = str(tmp_path / "flipped.zarr")
    TrajectoryStore.create(url, small_spec, chunk_size=4)
    solve_chunk(url, 0)
    group = zarr.open_group(url, mode="r+")
    group["status"][8:10] = schema.SOLVED  # chunk 2 says solved, holds only the template's NaN
    report = check_store(url, sample=4)
    errors = {f.what: f.detail for f in report.findings if f.severity == "error"}
    assert errors["non-finite solved data"].endswith("solved scenarios 8, 9")
    assert report.pending_chunks == [1]  # chunk 1 is honestly pending: a note, not an error
    assert any(f.what == "pending chunks" and f.severity == "note" for f in report.findings)


def test_a_chunk_written_without_its_commit_mark_is_partial_not_an_error(copy_of):
    # The data and status went in, the work-unit index entry (the commit mark) did not.
    (copy_of / schema.WORK_UNIT_INDEX / "c.2.0").unlink()
    report = check_store(str(copy_of), sample=4)
    assert report.ok and report.partial_chunks == [2] and report.pending_chunks == []


def test_a_status_that_disagrees_with_its_commit_mark_is_found(copy_of):
    group = zarr.open_group(str(copy_of), mode="r+")
    group["status"][8:10] = schema.PENDING  # the index still says chunk 2 is done
    errors = {f.what: f.detail for f in check_store(str(copy_of), sample=4).findings if f.severity == "error"}
    assert set(errors) == {"work-unit index"} and "chunks 2 " in errors["work-unit index"]


def test_stored_inputs_outside_the_bounds_and_tampered_states_are_found(copy_of, solved_store):
    plant = solved_store.spec.plant
    group = zarr.open_group(str(copy_of), mode="r+")
    group["u"][2, 3, 0] = plant.input_upper[0] + 1.0
    report = check_store(str(copy_of), sample=10)
    errors = {f.what: f.detail for f in report.findings if f.severity == "error"}
    assert errors["input bounds"].endswith("scenarios 2")
    assert "scenarios 2" in errors["re-simulation"]  # x no longer follows from u
