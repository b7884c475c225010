"""The bad-input catalog (docs/reliability.md): every row is refused early, in one line
that names the field and the problem, and leaves an existing store byte-for-byte as it was.

Configs are probed the way a user reaches them: ``generate`` through the CLI with a YAML
``--config`` file (the YAML spellings ``.nan``, ``.inf``, ``-.inf``), the other flows
through the parameters a Prefect UI run or a deployment sends (``validate_parameters``),
and through the one-line message the CLI prints for a ValidationError.
"""

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import yaml
from prefect.exceptions import ParameterTypeError
from pydantic import ValidationError
from typer.testing import CliRunner

from flows.cli import app, validation_line
from flows.config import GenerateConfig
from flows.generate import generate
from flows.nightly import generate_nightly
from flows.reproduce import ReproduceConfig, reproduce
from flows.sweep import SweepConfig, sweep
from tests.conftest import make_store

NON_FINITE = {"NaN": float("nan"), "+inf": float("inf"), "-inf": float("-inf")}

#: The numeric fields of each flow's config: (what a user writes, the field the message names).
#: The value is put where ``{}`` stands.
GENERATE_NUMERIC = {
    "n_scenarios": ({"n_scenarios": "{}"}, "n_scenarios"),
    "seed": ({"seed": "{}"}, "seed"),
    "horizon": ({"horizon": "{}"}, "horizon"),
    "dt": ({"dt": "{}"}, "dt"),
    "substeps": ({"substeps": "{}"}, "substeps"),
    "w_sigma": ({"w_sigma": ["{}"]}, "w_sigma.0"),
    "ipopt_options": ({"ipopt_options": {"tol": "{}"}}, "ipopt_options.tol"),
    "chunk_size": ({"chunk_size": "{}"}, "chunk_size"),
    "workers": ({"workers": "{}"}, "workers"),
}
SWEEP_NUMERIC = {
    "M": ({"M": ["{}"]}, "M.0"),
    "m": ({"m": ["{}"]}, "m.0"),
    "n_q": ({"n_q": ["{}"]}, "n_q.0"),
    "seeds": ({"seeds": ["{}"]}, "seeds.0"),
    "workers": ({"workers": "{}"}, "workers"),
}
REPRODUCE_NUMERIC = {
    "horizon": ({"horizon": "{}"}, "horizon"),
    "M": ({"M": "{}"}, "M"),
    "m_values": ({"m_values": ["{}"]}, "m_values.0"),
    "n_q": ({"n_q": "{}"}, "n_q"),
    "n_v": ({"n_v": "{}"}, "n_v"),
    "workers": ({"workers": "{}"}, "workers"),
}

BASE_GENERATE = {"model": "van_der_pol", "n_scenarios": 8, "seed": 3, "horizon": 20}


def _fill(template, value):
    if template == "{}":
        return value
    if isinstance(template, dict):
        return {key: _fill(item, value) for key, item in template.items()}
    if isinstance(template, list):
        return [_fill(item, value) for item in template]
    return template


def _digest(path: Path) -> str:
    """Hash of a file, or of every file under a directory (name and bytes)."""
    path = Path(path)
    digest = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for file in files:
        digest.update(str(file.relative_to(path) if file != path else file.name).encode())
        digest.update(file.read_bytes())
    return digest.hexdigest()


@pytest.fixture(scope="module")
def existing_store(tmp_path_factory):
    """A solved campaign of BASE_GENERATE's model that every probe must leave unchanged."""
    root = tmp_path_factory.mktemp("catalog")
    return Path(make_store(root, "existing", n_scenarios=8, seed=3))


def _cli(*args):
    result = CliRunner().invoke(app, [str(arg) for arg in args])
    return result.exit_code, result.stderr.strip(), result.stdout


def assert_one_line_naming(code, stderr, *needles):
    assert code == 2, (code, stderr)
    assert stderr and "\n" not in stderr, f"not one line: {stderr!r}"
    assert "Traceback" not in stderr
    for needle in needles:
        assert needle in stderr, (needle, stderr)


# -- NaN and +-inf in every numeric field of every config ------------------------------


@pytest.mark.parametrize("spelling", NON_FINITE)
@pytest.mark.parametrize("field", GENERATE_NUMERIC)
def test_generate_cli_refuses_non_finite_numbers(field, spelling, existing_store, tmp_path):
    template, named = GENERATE_NUMERIC[field]
    fields = {**BASE_GENERATE, "store": str(existing_store), **_fill(template, NON_FINITE[spelling])}
    config = tmp_path / "campaign.yaml"
    config.write_text(yaml.safe_dump(fields))  # writes .nan / .inf / -.inf
    before = _digest(existing_store)
    assert_one_line_naming(*_cli("generate", "--config", config)[:2], f"{named}: not a finite number")
    assert _digest(existing_store) == before


def test_generate_cli_refuses_json_infinity(existing_store, tmp_path):
    config = tmp_path / "campaign.json"
    config.write_text(
        '{"model": "van_der_pol", "n_scenarios": 8, "seed": 3, "dt": Infinity, '
        f'"store": {json.dumps(str(existing_store))}}}'
    )
    before = _digest(existing_store)
    assert_one_line_naming(*_cli("generate", "--config", config)[:2], "dt: not a finite number")
    assert _digest(existing_store) == before


def _refused_everywhere(config_class, flow, parameters, named, problem="not a finite number"):
    """The config refuses it (the CLI's one line names the field) and so does Prefect,
    for a UI run or a deployment, before the flow runs."""
    with pytest.raises(ValidationError) as error:
        config_class(**parameters)
    line = validation_line("config", error.value)
    assert "\n" not in line and f"{named}: {problem}" in line, line
    with pytest.raises(ParameterTypeError, match=named.split(".")[0]):
        flow.validate_parameters({"config": parameters})


@pytest.mark.parametrize("spelling", NON_FINITE)
@pytest.mark.parametrize("field", GENERATE_NUMERIC)
def test_nightly_refuses_non_finite_numbers(field, spelling, existing_store):
    template, named = GENERATE_NUMERIC[field]
    parameters = {
        **BASE_GENERATE,
        "store": str(existing_store.parent / "{date}.zarr"),
        **_fill(template, NON_FINITE[spelling]),
    }
    before = _digest(existing_store)
    _refused_everywhere(GenerateConfig, generate_nightly, parameters, named)
    assert _digest(existing_store) == before


@pytest.mark.parametrize("spelling", NON_FINITE)
@pytest.mark.parametrize("field", SWEEP_NUMERIC)
def test_sweep_refuses_non_finite_numbers(field, spelling, existing_store, tmp_path):
    template, named = SWEEP_NUMERIC[field]
    parameters = {
        "train_store": str(existing_store),
        "ideal_store": str(existing_store),
        "nominal_store": str(existing_store),
        "results": str(tmp_path / "results"),
        **_fill(template, NON_FINITE[spelling]),
    }
    before = _digest(existing_store)
    _refused_everywhere(SweepConfig, sweep, parameters, named)
    assert _digest(existing_store) == before and not (tmp_path / "results").exists()


@pytest.mark.parametrize("spelling", NON_FINITE)
@pytest.mark.parametrize("field", REPRODUCE_NUMERIC)
def test_reproduce_refuses_non_finite_numbers(field, spelling, tmp_path):
    template, named = REPRODUCE_NUMERIC[field]
    parameters = {"out": str(tmp_path / "out"), **_fill(template, NON_FINITE[spelling])}
    _refused_everywhere(ReproduceConfig, reproduce, parameters, named)
    assert not (tmp_path / "out").exists()


def test_reproduce_cli_refuses_a_non_finite_worker_count(tmp_path):
    """Click's own usage error (a short box, no traceback) for a flag typed as an integer."""
    result = CliRunner().invoke(
        app, ["reproduce", "--out", str(tmp_path / "out"), "--workers", "nan"], env={"COLUMNS": "200"}
    )
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "Invalid value for '--workers'" in result.stderr and "valid integer" in result.stderr
    assert not (tmp_path / "out").exists()


# -- strict booleans ---------------------------------------------------------------------

STRICT_BOOLEANS = {
    "nominal_w 'yes'": ({"nominal_w": "yes"}, "nominal_w: must be true or false"),
    "nominal_w 'false'": ({"nominal_w": "false"}, "nominal_w: must be true or false"),
    "nominal_w 1": ({"nominal_w": 1}, "nominal_w: must be true or false"),
    "ipopt option true": (
        {"ipopt_options": {"print_timing_statistics": True}},
        "ipopt_options.print_timing_statistics: the solver takes 'yes' / 'no'",
    ),
    "ipopt option 'nan'": ({"ipopt_options": {"tol": "nan"}}, "ipopt_options.tol: not a finite number"),
}


@pytest.mark.parametrize("row", STRICT_BOOLEANS)
def test_generate_cli_refuses_loose_booleans(row, existing_store, tmp_path):
    change, message = STRICT_BOOLEANS[row]
    config = tmp_path / "campaign.yaml"
    config.write_text(yaml.safe_dump({**BASE_GENERATE, "store": str(existing_store), **change}))
    before = _digest(existing_store)
    assert_one_line_naming(*_cli("generate", "--config", config)[:2], message)
    assert _digest(existing_store) == before


@pytest.mark.parametrize("row", STRICT_BOOLEANS)
def test_nightly_refuses_loose_booleans(row, existing_store):
    change, message = STRICT_BOOLEANS[row]
    named, _, problem = message.partition(": ")
    parameters = {**BASE_GENERATE, "store": str(existing_store.parent / "{date}.zarr"), **change}
    _refused_everywhere(GenerateConfig, generate_nightly, parameters, named, problem)


# -- what --store and --out name ---------------------------------------------------------


def _plain_file(path: Path) -> Path:
    path.write_text("not a store\n")
    return path


def _foreign_directory(path: Path) -> Path:
    path.mkdir()
    (path / "notes.txt").write_text("my own files\n")
    return path


def _damaged(change):
    def make(path: Path, existing: Path) -> Path:
        shutil.copytree(existing, path)
        change(path / "zarr.json")
        return path

    return make


def _truncate(metadata: Path) -> None:
    metadata.write_bytes(metadata.read_bytes()[:150])


def _not_a_group(metadata: Path) -> None:
    metadata.write_text("[]")


def _garble_config(metadata: Path) -> None:
    meta = json.loads(metadata.read_text())
    meta["attributes"]["campaign_config"] = '{"model": "van_der_pol", "n_scenarios": '
    metadata.write_text(json.dumps(meta))


def _drop_config(metadata: Path) -> None:
    meta = json.loads(metadata.read_text())
    del meta["attributes"]["campaign_config"]
    metadata.write_text(json.dumps(meta))


def _drop_status(metadata: Path) -> None:
    meta = json.loads(metadata.read_text())
    del meta["consolidated_metadata"]["metadata"]["status"]
    metadata.write_text(json.dumps(meta))


STORE_TARGETS = {
    "plain file": (lambda path, existing: _plain_file(path), ["is a file, not a store directory"]),
    "non-store directory": (
        lambda path, existing: _foreign_directory(path),
        ["is a directory that is not a campaign store", "zarr.json"],
    ),
    "truncated zarr.json": (_damaged(_truncate), ["is damaged", "zarr.json is not valid JSON"]),
    "zarr.json not a group": (_damaged(_not_a_group), ["is damaged", "zarr.json", "zarr v3 group"]),
    "garbled campaign_config": (_damaged(_garble_config), ["is damaged", "campaign_config", "zarr.json"]),
    "no campaign_config (interrupted creation)": (_damaged(_drop_config), ["not a complete mpc-data-factory store"]),
    "no status array": (_damaged(_drop_status), ["is damaged", "status"]),
}


@pytest.mark.parametrize("target", STORE_TARGETS)
@pytest.mark.parametrize("command", ["generate", "info"])
def test_store_that_is_not_a_usable_store(command, target, existing_store, tmp_path):
    make, needles = STORE_TARGETS[target]
    path = make(tmp_path / "target.zarr", existing_store)
    before, existing_before = _digest(path), _digest(existing_store)
    if command == "generate":
        args = ["generate", "--store", path, "--model", "van_der_pol", "--n-scenarios", 8, "--seed", 3, "--horizon", 20]
    else:
        args = ["info", path]
    code, stderr, _ = _cli(*args)
    assert_one_line_naming(code, stderr, f"store: {path}", *needles)
    assert _digest(path) == before and _digest(existing_store) == existing_before


def test_info_on_a_missing_path(tmp_path):
    code, stderr, _ = _cli("info", tmp_path / "missing.zarr")
    assert_one_line_naming(code, stderr, f"store: no campaign store at {tmp_path / 'missing.zarr'}")
    assert not (tmp_path / "missing.zarr").exists()


def test_debug_shows_the_traceback(tmp_path):
    result = CliRunner().invoke(app, ["--debug", "info", str(tmp_path / "missing.zarr")])
    assert result.exit_code == 1
    assert isinstance(result.exception, FileNotFoundError)


def test_generate_on_a_store_of_another_campaign(existing_store):
    before = _digest(existing_store)
    code, stderr, _ = _cli(
        "generate",
        "--store",
        existing_store,
        "--model",
        "van_der_pol",
        "--n-scenarios",
        8,
        "--seed",
        4,
        "--horizon",
        20,
    )
    assert_one_line_naming(code, stderr, "seed: stored 3, given 4", "nothing was written")
    assert _digest(existing_store) == before


def test_reproduce_out_naming_a_file(tmp_path):
    out = _plain_file(tmp_path / "out")
    before = _digest(out)
    assert_one_line_naming(*_cli("reproduce", "--out", out)[:2], f"--out: {out} is a file")
    assert _digest(out) == before


def test_generate_cli_on_a_store_in_use(existing_store):
    """One writer per store: another run's live lease refuses this one, naming its owner."""
    import os

    from storage.lease import StoreLease

    before = _digest(existing_store)
    with StoreLease(str(existing_store), ttl=60):
        code, stderr, _ = _cli(
            "generate",
            "--store",
            existing_store,
            "--model",
            "van_der_pol",
            "--n-scenarios",
            8,
            "--seed",
            3,
            "--horizon",
            20,
        )
    assert_one_line_naming(
        code, stderr, f"store: {existing_store} is in use by", f"pid {os.getpid()}", "nothing was written"
    )
    assert _digest(existing_store) == before


def test_generate_flow_on_a_store_in_use(prefect_server, existing_store):
    """A UI run takes the lease in the flow, before it plans, creates or writes anything."""
    from storage.lease import StoreBusy, StoreLease

    before = _digest(existing_store)
    with StoreLease(str(existing_store), ttl=60):
        with pytest.raises(StoreBusy, match="is in use by"):
            generate(GenerateConfig(**BASE_GENERATE, store=str(existing_store), workers=1))
    assert _digest(existing_store) == before


# -- M, m and n_q out of range in the sweep ---------------------------------------------

SWEEP_CONFIG_RANGES = {
    "M -1": ({"M": [-1]}, "M.0: Input should be greater than or equal to 0"),
    "m 0": ({"m": [0]}, "m.0: Input should be greater than or equal to 1"),
    "n_q 0": ({"n_q": [0]}, "n_q.0: Input should be greater than or equal to 1"),
    "M 2.5": ({"M": [2.5]}, "M.0: Input should be a valid integer"),
    "m empty": ({"m": []}, "m: List should have at least 1 item"),
}


@pytest.mark.parametrize("row", SWEEP_CONFIG_RANGES)
def test_sweep_config_ranges(row, validation_stores, tmp_path):
    change, message = SWEEP_CONFIG_RANGES[row]
    parameters = {
        "train_store": validation_stores["train"],
        "ideal_store": validation_stores["ideal"],
        "nominal_store": validation_stores["nominal"],
        "results": str(tmp_path / "r"),
        **change,
    }
    named, _, problem = message.partition(": ")
    _refused_everywhere(SweepConfig, sweep, parameters, named, problem)


SWEEP_GRID_RANGES = {
    "M + m > N": ({"M": [2], "m": [19]}, r"M + m: must be <= N = 20"),
    "M >= N": ({"M": [20], "m": [1]}, r"M: must be < N = 20, got 20"),
    "n_q > solved": ({"M": [2], "m": [4], "n_q": [17]}, r"n_q: must be <= 16"),
}


@pytest.mark.parametrize("row", SWEEP_GRID_RANGES)
def test_sweep_grid_out_of_range_for_the_stores(row, prefect_server, validation_stores, tmp_path):
    change, message = SWEEP_GRID_RANGES[row]
    before = {name: _digest(url) for name, url in validation_stores.items()}
    config = SweepConfig(
        train_store=validation_stores["train"],
        ideal_store=validation_stores["ideal"],
        nominal_store=validation_stores["nominal"],
        results=str(tmp_path / "r"),
        workers=1,
        **change,
    )
    with pytest.raises(ValueError) as error:
        sweep(config)
    assert message in str(error.value)
    assert {name: _digest(url) for name, url in validation_stores.items()} == before
    assert not (tmp_path / "r").exists()


def test_generate_flow_refuses_a_plain_file_as_store(prefect_server, tmp_path):
    """A UI run reaches the same store check inside the flow, before anything is written."""
    from storage.store import StoreError

    path = _plain_file(tmp_path / "plain")
    with pytest.raises(StoreError, match="is a file"):
        generate(GenerateConfig(**BASE_GENERATE, store=str(path), workers=1))
    assert path.read_text() == "not a store\n"


def test_the_docs_table_counts_and_names_every_row():
    rows = (
        2 * 3 * len(GENERATE_NUMERIC)
        + 1
        + 3 * len(SWEEP_NUMERIC)
        + 3 * len(REPRODUCE_NUMERIC)
        + 1
        + 2 * len(STRICT_BOOLEANS)
        + 2 * len(STORE_TARGETS)
        + 6
        + len(SWEEP_CONFIG_RANGES)
        + len(SWEEP_GRID_RANGES)
    )
    text = (Path(__file__).resolve().parents[2] / "docs" / "reliability.md").read_text()
    assert f"**{rows} rows**" in text
    for field in (*GENERATE_NUMERIC, *SWEEP_NUMERIC, *REPRODUCE_NUMERIC):
        assert f"`{field}`" in text, field
    for message in (
        "is a file, not a store directory",
        "is a directory that is not a campaign store",
        "is not valid JSON",
        "zarr v3 group",
        "campaign_config",
        "lists no status array",
        "no campaign store at",
        "--out: PATH is a file",
        "made for another campaign",
        "is in use by",
    ):
        assert message in text, message


# -- Solver options the solvers themselves refuse (asked before anything starts) ---------

SOLVER_OPTION_ROWS = {
    "unknown IPOPT option, nlp_solver ipopt": (
        {"nlp_solver": "ipopt", "ipopt_options": {"no_such_option": 3}},
        "ipopt_options.no_such_option: ipopt refuses it (No such IPOPT option: no_such_option",
    ),
    "unknown IPOPT option, fatrop (the default)": (
        {"ipopt_options": {"no_such_option": 3}},
        "ipopt_options.no_such_option: ipopt refuses it (No such IPOPT option",
    ),
    "unknown fatrop option": (
        {"fatrop_options": {"no_such_option": 1}},
        "fatrop_options.no_such_option: fatrop refuses it (Fatrop option not supported: no_such_option",
    ),
    "IPOPT option of the wrong type": (
        {"ipopt_options": {"tol": "tight"}},
        "ipopt_options.tol: ipopt refuses it (type mismatch; given 'tight')",
    ),
}


@pytest.mark.parametrize("row", SOLVER_OPTION_ROWS)
def test_generate_cli_refuses_solver_options_the_solvers_refuse(row, existing_store, tmp_path):
    """Checked by IPOPT and fatrop on a toy NLP before the lease, the server or the cluster:
    before, every chunk failed after its retries (ipopt), or fatrop took them silently."""
    extra, message = SOLVER_OPTION_ROWS[row]
    config = tmp_path / "campaign.yaml"
    config.write_text(yaml.safe_dump({**BASE_GENERATE, "store": str(existing_store), **extra}))
    before = _digest(existing_store)
    code, stderr, stdout = _cli("generate", "--config", config)
    assert_one_line_naming(code, stderr, message, "nothing was written")
    assert "temporary server" not in stdout
    assert _digest(existing_store) == before


def test_generate_flow_refuses_solver_options_before_the_lease(prefect_server, tmp_path):
    """A UI run meets the same check in the flow: no lease taken, no store created."""
    from optimal_control.ocp import SolverOptionError
    from storage.lease import lease_url

    url = str(tmp_path / "new.zarr")
    with pytest.raises(SolverOptionError, match="No such IPOPT option"):
        generate(GenerateConfig(**BASE_GENERATE, store=url, workers=1, ipopt_options={"no_such_option": 3}))
    assert not Path(url).exists() and not Path(lease_url(url)).exists()


def test_generate_cli_on_a_busy_store_is_refused_before_any_server_naming_host_pid_and_command(existing_store):
    """The lease is taken by the CLI itself, before Prefect or Dask start: a busy store is
    refused in one line naming its owner by host, pid and command, with no traceback
    in a log (before: after a server and a cluster started, naming `engine.py`)."""
    import os
    import socket

    from storage.lease import StoreLease

    before = _digest(existing_store)
    with StoreLease(str(existing_store), ttl=60, command="mpc-factory generate --store elsewhere"):
        code, stderr, stdout = _cli(
            "generate",
            "--store",
            existing_store,
            "--model",
            "van_der_pol",
            "--n-scenarios",
            8,
            "--seed",
            3,
            "--horizon",
            20,
        )
    assert_one_line_naming(
        code, stderr, f"@{socket.gethostname()} pid {os.getpid()}", "`mpc-factory generate --store elsewhere`"
    )
    assert "temporary server" not in stdout and "cluster" not in stdout
    assert _digest(existing_store) == before


# -- Booleans where a count is expected (a bool is an int to Python) ---------------------

COUNT_ROWS = {
    "derive_training_set(M=True)": ("derive", {"M": True, "m": 2}, "M: must be an integer >= 0, got True"),
    "derive_training_set(m=True)": ("derive", {"M": 2, "m": True}, "m: must be an integer >= 1, got True"),
    "TrajectoryStore.create(chunk_size=True)": ("create", {}, "chunk_size: must be an integer >= 1, got True"),
    "output_windows(M=False)": ("windows", {}, "M: must be an integer >= 0, got False"),
}


@pytest.mark.parametrize("row", COUNT_ROWS)
def test_booleans_are_refused_where_a_count_is_expected(row, existing_store, tmp_path):
    """Before: derive_training_set(M=True) was taken as M = 1."""
    import numpy as np
    import xarray as xr

    from closed_loop.windows import output_windows
    from optimal_control.campaign import CampaignSpec
    from storage.store import TrajectoryStore
    from storage.training import derive_training_set

    how, arguments, message = COUNT_ROWS[row]
    before = _digest(existing_store)
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        if how == "derive":
            derive_training_set(xr.open_zarr(str(existing_store)), **arguments)
        elif how == "create":
            TrajectoryStore.create(str(tmp_path / "new.zarr"), CampaignSpec(**BASE_GENERATE), chunk_size=True)
        else:
            output_windows(np.zeros((1, 5, 1)), False)
    assert _digest(existing_store) == before
    assert not (tmp_path / "new.zarr").exists()
