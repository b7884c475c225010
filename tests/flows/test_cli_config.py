"""Every command that takes ``--config`` reads it the same way: the defaults of its flags,
then the file, then only the flags actually given (a flag left out never overrides the
file, as solve-local's defaults once did: 48 reactor scenarios instead of the file's 3)."""

import json
from pathlib import Path

import pytest
import typer.main
import yaml
from typer.testing import CliRunner

from flows.cli import app

CASES = {
    "generate": (
        {"model": "van_der_pol", "n_scenarios": 3, "seed": 4, "store": "{tmp}/file.zarr", "chunk_size": 2},
        ["--seed", "9"],
        {"model": "van_der_pol", "n_scenarios": 3, "seed": 9, "store": "{tmp}/file.zarr", "chunk_size": 2},
    ),
    "solve-local": (
        {"model": "van_der_pol", "n_scenarios": 3, "seed": 4, "store": "{tmp}/file.zarr", "horizon": 15},
        ["--seed", "9", "--chunk-size", "3"],
        {"model": "van_der_pol", "n_scenarios": 3, "seed": 9, "horizon": 15, "chunk_size": 3, "nominal_w": False},
    ),
    "reproduce": (
        {"scale": "paper", "out": "{tmp}/out", "n_q": 30, "baselines_every": 5, "model": "van_der_pol"},
        ["--n-v", "12"],
        {"scale": "paper", "out": "{tmp}/out", "n_q": 30, "n_v": 12, "baselines_every": 5, "baselines": False},
    ),
    "aggregate": (
        {"train_store": "{tmp}/t.zarr", "ideal_store": "{tmp}/i.zarr", "nominal_store": "{tmp}/n.zarr", "M": 5},
        ["--m", "50", "--rounds", "1"],
        {"train_store": "{tmp}/t.zarr", "ideal_store": "{tmp}/i.zarr", "M": 5, "m": 50, "rounds": 1, "seeds": [0]},
    ),
    "certify": (
        {"epsilon": 0.1, "delta": 0.01, "gap": 0.2, "out": "{tmp}/cert"},
        ["--gap", "0.3"],
        {"controller": "{tmp}/controller", "epsilon": 0.1, "delta": 0.01, "gap": 0.3, "out": "{tmp}/cert"},
    ),
}
#: The positional arguments a command needs beside its config (certify's CONTROLLER_DIR).
ARGUMENTS = {"certify": ["{tmp}/controller"]}


def _arguments(command: str, tmp) -> list[str]:
    """``command``'s positional arguments, made to exist (a controller directory has its controller.json)."""
    arguments = [_filled(argument, tmp) for argument in ARGUMENTS.get(command, [])]
    for argument in arguments:
        Path(argument).mkdir(parents=True, exist_ok=True)
        (Path(argument) / "controller.json").write_text("{}")
    return arguments


def _commands_taking_config() -> set[str]:
    group = typer.main.get_command(app)
    return {name for name, command in group.commands.items() if any(p.name == "config" for p in command.params)}


def test_every_command_with_a_config_is_covered():
    assert _commands_taking_config() == set(CASES)


def _filled(value, tmp):
    if isinstance(value, dict):
        return {k: _filled(v, tmp) for k, v in value.items()}
    return value.replace("{tmp}", str(tmp)) if isinstance(value, str) else value


@pytest.mark.parametrize("command", sorted(CASES))
@pytest.mark.parametrize("form", ["yaml", "json"])
def test_the_file_then_only_the_flags_given(command, form, tmp_path):
    file_fields, flags, expected = (
        _filled(part, tmp_path) if isinstance(part, dict) else part for part in CASES[command]
    )
    path = tmp_path / f"config.{form}"
    path.write_text(yaml.safe_dump(file_fields) if form == "yaml" else json.dumps(file_fields))
    arguments = _arguments(command, tmp_path)
    result = CliRunner().invoke(app, [command, *arguments, "--config", str(path), *flags, "--show-config"])
    assert result.exit_code == 0, result.output
    shown = json.loads(result.stdout)
    assert {name: shown[name] for name in expected} == expected


@pytest.mark.parametrize("command", sorted(CASES))
def test_an_unknown_field_in_the_file_is_refused_by_name(command, tmp_path):
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump({**_filled(CASES[command][0], tmp_path), "n_sceanrios": 3}))
    arguments = _arguments(command, tmp_path)
    result = CliRunner().invoke(app, [command, *arguments, "--config", str(path), "--show-config"])
    assert result.exit_code == 2, result.output
    assert "n_sceanrios" in result.output


def test_solve_local_solves_the_campaign_of_its_config(tmp_path):
    """The issue's config, run for real: 3 van der Pol scenarios of seed 4, not the flags' defaults."""
    from storage.store import TrajectoryStore

    store = tmp_path / "vdp.zarr"
    path = tmp_path / "vdp.yaml"
    path.write_text(yaml.safe_dump({"model": "van_der_pol", "n_scenarios": 3, "seed": 4, "horizon": 20}))
    result = CliRunner().invoke(app, ["solve-local", "--store", str(store), "--config", str(path)])
    assert result.exit_code == 0, result.output
    handle = TrajectoryStore(str(store))
    assert (handle.spec.model, handle.n_scenarios, handle.spec.seed) == ("van_der_pol", 3, 4)
    assert handle.counts()["pending"] == 0


@pytest.mark.parametrize("command", ["generate", "reproduce", "aggregate"])
@pytest.mark.parametrize(
    ("flag", "expected"), [([], "file"), (["--cluster", "slurm"], "file"), (["--cluster", "local"], None)]
)
def test_the_cluster_section_and_the_cluster_flag(command, flag, expected, tmp_path):
    """--cluster slurm keeps the file's section (its jobs, partition, ...); --cluster local drops it."""
    section = {"jobs": 3, "cores": 2, "memory": "3GiB", "walltime": "02:00:00", "partition": "short", "account": "lab"}
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump({**_filled(CASES[command][0], tmp_path), "cluster": section}))
    result = CliRunner().invoke(app, [command, "--config", str(path), *flag, "--show-config"])
    assert result.exit_code == 0, result.output
    shown = json.loads(result.stdout)["cluster"]
    if expected is None:
        assert shown is None
    else:
        assert {name: shown[name] for name in section} == section and shown["kind"] == "slurm"


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ({"memory": "lots"}, "cluster.memory: must be an amount of at least 1MiB like 2GiB or 500MB, got 'lots'"),
        ({"walltime": "1 hour"}, "cluster.walltime: must be Slurm's [D-]HH:MM:SS (or MM, MM:SS), got '1 hour'"),
        ({"jobs": 0}, "cluster.jobs: Input should be greater than or equal to 1"),
        ({"queue": "short"}, "cluster.queue: Extra inputs are not permitted"),
    ],
)
def test_a_bad_cluster_section_is_refused_in_one_line(section, message, tmp_path):
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump({**_filled(CASES["generate"][0], tmp_path), "cluster": section}))
    result = CliRunner().invoke(app, ["generate", "--config", str(path), "--show-config"])
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.output.split())


def test_a_slurm_cluster_with_a_dask_address_is_refused(tmp_path):
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump({**_filled(CASES["generate"][0], tmp_path), "cluster": "slurm"}))
    result = CliRunner().invoke(app, ["generate", "--config", str(path), "--dask-address", "tcp://h:8786"])
    assert result.exit_code == 2, result.output
    assert "cluster: a Slurm cluster starts its own scheduler" in " ".join(result.output.split())


def test_a_dropout_rate_without_the_baselines_is_refused_in_one_line(tmp_path):
    result = CliRunner().invoke(
        app, ["reproduce", "--out", str(tmp_path / "out"), "--dropout-rate", "0.1", "--show-config"]
    )
    assert result.exit_code == 2, result.output
    assert "dropout_rate: 0.1 runs the baselines' controllers under dropouts; add --baselines" in result.output
    shown = CliRunner().invoke(
        app, ["reproduce", "--out", str(tmp_path / "out"), "--baselines", "--dropout-rate", "0.1", "--show-config"]
    )
    assert shown.exit_code == 0, shown.output
    assert json.loads(shown.stdout)["dropout_rate"] == 0.1
