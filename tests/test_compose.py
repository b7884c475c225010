"""docker-compose.yml and the Dockerfile, checked against the code without a Docker engine.

The compose file must parse; every service's image, command and environment must agree
with the code: the runner's Prefect API URL points at the prefect-server service, its
Dask address at the dask-scheduler service (which listens on that port, and the workers
connect to it), the shared ``stores`` volume is mounted where the store-root variable
says, and each container command parses with the CLI that the image installs (the
same pinned versions as this environment: the image installs ``constraints.txt``).

Safe by default (docs/reliability.md): ports on 127.0.0.1 only, the Dask scheduler not
published, credentials only from the git-ignored ``.env`` (``.env.example`` is the
committed template), basic auth on the Prefect API, the dashboard's websocket limited
to its own origin. The file is read as compose reads it: variables interpolated from
``.env.example`` (never from a developer's ``.env``).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import tomllib
from importlib.metadata import entry_points
from pathlib import Path
from urllib.parse import urlsplit

import pytest
import yaml  # the `test` extra's pyyaml

from flows import deploy_settings as ds

ROOT = Path(__file__).resolve().parents[1]
COMPOSE_FILE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
ENV_EXAMPLE = ROOT / ".env.example"

OUR_SERVICES = ("prefect-server", "dask-scheduler", "dask-worker", "runner", "dashboard")
STORE_SERVICES = ("runner", "dask-worker", "dashboard")
STORES_VOLUME = "stores"


# --------------------------------------------------------------------------- helpers


class MissingVariable(KeyError):
    """A ``${VAR:?message}`` (or ``${VAR?message}``) whose variable is not set."""


_VARIABLE = re.compile(
    r"\$(?:(?P<escaped>\$)|\{(?P<braced>[A-Za-z_][A-Za-z0-9_]*)"
    r"(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}|(?P<bare>[A-Za-z_][A-Za-z0-9_]*))"
)


def interpolate(value, variables: dict[str, str]):
    """Compose's variable interpolation (``$$``, ``$VAR``, ``${VAR}``, ``${VAR:-default}``,
    ``${VAR-default}``, ``${VAR:?error}``, ``${VAR?error}``) over a parsed compose file."""
    if isinstance(value, dict):
        return {key: interpolate(item, variables) for key, item in value.items()}
    if isinstance(value, list):
        return [interpolate(item, variables) for item in value]
    if not isinstance(value, str):
        return value

    def substitute(match: re.Match) -> str:
        if match["escaped"]:
            return "$"
        name = match["braced"] or match["bare"]
        op, arg = match["op"], match["arg"]
        present = name in variables and (variables[name] != "" or not (op or "").startswith(":"))
        if present:
            return variables[name]
        if op in (":?", "?"):
            raise MissingVariable(f"{name}: {arg}")
        return arg if op in (":-", "-") else ""

    return _VARIABLE.sub(substitute, value)


def env_file(path: Path) -> dict[str, str]:
    """KEY=VALUE lines of an env file (comments and blank lines skipped)."""
    values = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, _, value = line.partition("=")
            values[key.strip()] = value.strip().strip("\"'")
    return values


@pytest.fixture(scope="module")
def raw_compose() -> dict:
    data = yaml.safe_load(COMPOSE_FILE.read_text())
    assert isinstance(data, dict) and isinstance(data.get("services"), dict)
    return data


@pytest.fixture(scope="module")
def example_env() -> dict[str, str]:
    return env_file(ENV_EXAMPLE)


@pytest.fixture(scope="module")
def compose(raw_compose, example_env) -> dict:
    """The file as ``docker compose --env-file .env.example config`` reads it."""
    return interpolate(raw_compose, example_env)


@pytest.fixture(scope="module")
def services(compose) -> dict:
    return compose["services"]


def env(service: dict) -> dict[str, str]:
    """A service's environment as a dict (compose allows a mapping or KEY=VALUE list)."""
    raw = service.get("environment") or {}
    if isinstance(raw, list):
        raw = dict(item.split("=", 1) if "=" in item else (item, None) for item in raw)
    return {str(k): (None if v is None else str(v)) for k, v in raw.items()}


def command(service: dict) -> list[str]:
    raw = service.get("command")
    assert raw, "service has no command"
    return shlex.split(raw) if isinstance(raw, str) else [str(t) for t in raw]


def option(tokens: list[str], name: str) -> str | None:
    """Value of ``--name VALUE`` or ``--name=VALUE`` in a command line."""
    for i, token in enumerate(tokens):
        if token == name and i + 1 < len(tokens):
            return tokens[i + 1]
        if token.startswith(name + "="):
            return token.split("=", 1)[1]
    return None


def mounts(service: dict) -> list[tuple[str, str, bool]]:
    """(source, target, read_only) of every volume entry, short or long syntax."""
    result = []
    for entry in service.get("volumes") or []:
        if isinstance(entry, str):
            parts = entry.split(":")
            source, target = parts[0], parts[1]
            modes = parts[2].split(",") if len(parts) > 2 else []
            result.append((source, target, "ro" in modes))
        else:
            result.append((entry.get("source"), entry["target"], bool(entry.get("read_only"))))
    return result


def published(service: dict) -> list[tuple[str | None, int]]:
    """(host address or None for all interfaces, container port) of every published port."""
    result = []
    for entry in service.get("ports") or []:
        if isinstance(entry, dict):
            result.append((entry.get("host_ip"), int(entry["target"])))
            continue
        parts = str(entry).split("/")[0].split(":")
        host_ip = parts[0] if len(parts) == 3 else None
        result.append((host_ip, int(parts[-1])))
    return result


def published_targets(service: dict) -> set[int]:
    """Container ports a service publishes."""
    targets = set()
    for entry in service.get("ports") or []:
        if isinstance(entry, dict):
            targets.add(int(entry["target"]))
        else:
            targets.add(int(str(entry).split("/")[0].rsplit(":", 1)[-1]))
    return targets


def host_port(url: str) -> tuple[str, int]:
    parts = urlsplit(url)
    assert parts.hostname and parts.port, f"{url!r} has no host:port"
    return parts.hostname, parts.port


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with comments dropped and continuation lines joined."""
    instructions, pending = [], ""
    for line in DOCKERFILE.read_text().splitlines():
        if not pending and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        full = (pending + line).strip()
        pending = ""
        keyword, _, args = full.partition(" ")
        instructions.append((keyword.upper(), args.strip()))
    return instructions


def exec_form(args: str) -> list[str]:
    return json.loads(args) if args.startswith("[") else shlex.split(args)


def console_scripts() -> set[str]:
    return {ep.name for ep in entry_points(group="console_scripts")}


# --------------------------------------------------------------------------- compose


def test_every_service_has_an_image_or_a_build(services):
    assert set(OUR_SERVICES) | {"postgres"} <= set(services)
    for name, service in services.items():
        assert service.get("image") or service.get("build"), f"{name}: no image and no build"


def test_our_services_run_the_image_built_from_the_dockerfile(services):
    images = set()
    for name in OUR_SERVICES:
        build = services[name].get("build")
        assert build, f"{name} does not build our image"
        context = build if isinstance(build, str) else build.get("context", ".")
        dockerfile = "Dockerfile" if isinstance(build, str) else build.get("dockerfile", "Dockerfile")
        assert (ROOT / context).resolve() == ROOT and (ROOT / context / dockerfile).resolve() == DOCKERFILE
        images.add(services[name].get("image"))
    assert len(images) == 1, f"one image for every factory service, got {images}"


def test_every_command_is_a_console_script_of_this_environment(services):
    installed = console_scripts()
    for name in OUR_SERVICES:
        program = command(services[name])[0]
        assert program in installed, f"{name}: {program!r} is not installed by our dependencies"


def test_runner_reports_to_the_prefect_server(services):
    runner, server = services["runner"], services["prefect-server"]
    url = env(runner)["PREFECT_API_URL"]
    assert host_port(url) == ("prefect-server", ds.PREFECT_PORT)
    assert urlsplit(url).path.rstrip("/") == "/api"
    tokens = command(server)
    assert tokens[:3] == ["prefect", "server", "start"]
    assert option(tokens, "--host") == "0.0.0.0"
    assert int(option(tokens, "--port") or 4200) == ds.PREFECT_PORT
    assert ds.PREFECT_PORT in published_targets(server)
    assert env(server)["PREFECT_SERVER_ANALYTICS_ENABLED"].lower() == "false"
    # Anything else that talks to the API talks to the same server.
    for name, service in services.items():
        if "PREFECT_API_URL" in env(service):
            assert env(service)["PREFECT_API_URL"] == url, name
    depends = runner.get("depends_on") or {}
    assert "prefect-server" in depends


def test_runner_dask_address_is_the_scheduler(services):
    runner, scheduler, worker = services["runner"], services["dask-scheduler"], services["dask-worker"]
    address = env(runner)[ds.DASK_ADDRESS_ENV]
    assert urlsplit(address).scheme == "tcp"
    assert host_port(address) == ("dask-scheduler", ds.DASK_SCHEDULER_PORT)

    tokens = command(scheduler)
    assert tokens[:2] == ["dask", "scheduler"]
    assert option(tokens, "--host") == "0.0.0.0"
    assert int(option(tokens, "--port")) == ds.DASK_SCHEDULER_PORT

    tokens = command(worker)
    assert tokens[:2] == ["dask", "worker"]
    assert tokens[2] == address, "the workers connect where the runner submits"
    assert option(tokens, "--nthreads") == "1", "IPOPT/MUMPS is not thread-safe"
    assert option(tokens, "--nworkers") == "1"
    assert int(worker["deploy"]["replicas"]) >= 2


def test_stores_volume_is_mounted_at_the_store_root(compose, services):
    assert STORES_VOLUME in (compose.get("volumes") or {})
    for name in STORE_SERVICES:
        service = services[name]
        root = env(service).get(ds.STORE_ROOT_ENV)
        assert root == ds.DEFAULT_CONTAINER_STORE_ROOT, f"{name}: {ds.STORE_ROOT_ENV}={root!r}"
        found = [m for m in mounts(service) if m[0] == STORES_VOLUME]
        assert [m[1] for m in found] == [root], f"{name}: stores volume not mounted at {root}"
        read_only = found[0][2]
        assert read_only == (name == "dashboard"), f"{name}: read_only={read_only}"


def test_prefect_database_is_the_postgres_service(compose, services):
    server, postgres = services["prefect-server"], services["postgres"]
    assert str(postgres["image"]).split(":")[0] == "postgres"
    url = urlsplit(env(server)["PREFECT_API_DATABASE_CONNECTION_URL"])
    assert url.scheme == "postgresql+asyncpg"
    assert url.hostname == "postgres"
    assert (url.port or 5432) == 5432
    pg = env(postgres)
    assert url.username == pg["POSTGRES_USER"]
    assert url.password == pg["POSTGRES_PASSWORD"]
    assert url.path.lstrip("/") == pg.get("POSTGRES_DB", pg["POSTGRES_USER"])
    # The asyncpg driver comes with the pinned dependencies the image installs.
    assert re.search(r"^asyncpg==", (ROOT / "constraints.txt").read_text(), re.MULTILINE)
    # Data survives restarts, and the server waits for a healthy database.
    data = [m for m in mounts(postgres) if m[1] == "/var/lib/postgresql/data"]
    assert data and data[0][0] in (compose.get("volumes") or {})
    assert postgres.get("healthcheck", {}).get("test")
    assert server["depends_on"]["postgres"]["condition"] == "service_healthy"


def test_dashboard_listens_on_its_published_port(services):
    dashboard = services["dashboard"]
    tokens = command(dashboard)
    assert tokens[:2] == ["mpc-factory", "dashboard"]
    assert int(option(tokens, "--port")) == ds.DASHBOARD_PORT
    assert option(tokens, "--address") == "0.0.0.0"
    assert ds.DASHBOARD_PORT in published_targets(dashboard)


def test_dask_and_prefect_commands_parse_with_the_installed_clis(services):
    """Parse (never run) each container's command with the real CLI objects: an unknown
    or misspelled flag, or a wrong value type, fails here as it would in the container."""
    import click

    dask_cli = {ep.name: ep for ep in entry_points(group="dask_cli")}
    parsed = {}
    for name in ("dask-scheduler", "dask-worker"):
        tokens = command(services[name])
        sub = dask_cli[tokens[1]].load()
        try:
            parsed[name] = sub.make_context(" ".join(tokens[:2]), tokens[2:]).params
        except click.UsageError as exc:  # pragma: no cover - the failure message
            pytest.fail(f"{name}: {' '.join(tokens)}: {exc}")
    assert int(parsed["dask-scheduler"]["port"]) == ds.DASK_SCHEDULER_PORT
    assert parsed["dask-worker"]["scheduler"] == env(services["runner"])[ds.DASK_ADDRESS_ENV]
    assert parsed["dask-worker"]["nthreads"] == 1

    import cyclopts
    from prefect.cli._app import _app as prefect_app  # the cyclopts app behind `prefect`

    tokens = command(services["prefect-server"])
    try:
        cmd, bound, _ = prefect_app.parse_args(tokens[1:], exit_on_error=False, print_error=False)
    except cyclopts.CycloptsError as exc:  # pragma: no cover - the failure message
        pytest.fail(f"prefect-server: {' '.join(tokens)}: {exc}")
    assert cmd.__name__ == "start"
    assert bound.arguments.get("host") == "0.0.0.0"
    assert int(bound.arguments.get("port", 4200)) == ds.PREFECT_PORT


def test_compose_commands_exist_in_cli(services):
    """The runner's and the dashboard's commands, and the image's default command, are
    real ``mpc-factory`` commands whose flags parse."""
    import click
    from typer.main import get_command

    from flows.cli import app

    group = get_command(app)
    cmd_line = [t for i, t in dockerfile_instructions() if i == "CMD"]
    lines = {name: command(services[name]) for name in ("runner", "dashboard")}
    lines["Dockerfile CMD"] = exec_form(cmd_line[-1])
    for where, tokens in lines.items():
        assert tokens[0] == "mpc-factory", where
        sub = group.commands.get(tokens[1])
        assert sub is not None, f"{where}: `mpc-factory {tokens[1]}` is not a command of flows.cli.app"
        try:
            sub.make_context(" ".join(tokens[:2]), tokens[2:])
        except click.UsageError as exc:
            pytest.fail(f"{where}: {' '.join(tokens)}: {exc}")


# --------------------------------------------------------------------------- Dockerfile


def test_dockerfile_installs_the_project_with_the_constraints():
    instructions = dockerfile_instructions()
    keywords = [i for i, _ in instructions]
    assert instructions[0] == ("FROM", "python:3.11-slim")
    runs = [args for i, args in instructions if i == "RUN"]
    assert any("apt-get install" in r and "build-essential" in r for r in runs), (
        "gcc is needed at run time (CasADi code generation)"
    )

    pip_index = [n for n, (i, a) in enumerate(instructions) if i == "RUN" and "pip install" in a]
    assert len(pip_index) == 1
    pip = shlex.split(instructions[pip_index[0]][1])
    pip = pip[pip.index("install") + 1 :]
    assert option(pip, "-c") == "constraints.txt" or option(pip, "--constraint") == "constraints.txt"
    assert "." in pip, "installs this project"
    copies = [shlex.split(a) for i, a in instructions[: pip_index[0]] if i == "COPY"]
    copied = {src for c in copies for src in c[:-1] if not src.startswith("--")}
    assert copied & {".", "constraints.txt"} and copied & {".", "pyproject.toml"}

    # The compose services give whole commands (dask, prefect, mpc-factory): no ENTRYPOINT.
    assert "ENTRYPOINT" not in keywords
    cmd = exec_form([a for i, a in instructions if i == "CMD"][-1])
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert cmd[0] in scripts, "the default command is the console script that pip installs"
    env_lines = " ".join(a for i, a in instructions if i == "ENV")
    assert f"{ds.STORE_ROOT_ENV}={ds.DEFAULT_CONTAINER_STORE_ROOT}" in env_lines


def test_dockerignore_keeps_the_local_environment_out():
    ignored = {line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()}
    assert {".venv", ".git"} <= ignored


# --------------------------------------------------------------------------- docker compose


def _compose_client() -> list[str] | None:
    """``docker compose`` (v2 plugin) if it answers, else a standalone ``docker-compose``."""
    if shutil.which("docker"):
        probe = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True)
        if probe.returncode == 0:
            return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


def test_docker_compose_config_validates(tmp_path):
    """``docker compose config`` validates the file against the Compose schema; it needs
    no daemon. Skipped only where no compose client is installed."""
    client = _compose_client()
    if client is None:
        pytest.skip("no docker compose plugin and no docker-compose binary")
    result = subprocess.run(
        [*client, "--env-file", str(ENV_EXAMPLE), "-f", str(COMPOSE_FILE), "config", "-q"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr or result.stdout
    # Without the credentials compose refuses to start (no .env: run it in an empty env dir).
    no_credentials = tmp_path / "empty.env"  # an empty file: some clients refuse /dev/null
    no_credentials.write_text("")
    empty = subprocess.run(
        [*client, "--env-file", str(no_credentials), "-f", str(COMPOSE_FILE), "config", "-q"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        env={"PATH": os.environ.get("PATH", "")},
    )
    assert empty.returncode != 0 and "POSTGRES_" in (empty.stderr + empty.stdout)


# --------------------------------------------------------------------------- safe by default


def test_ports_are_published_on_loopback_only(services):
    for name, service in services.items():
        for host_ip, port in published(service):
            assert host_ip == "127.0.0.1", f"{name}: port {port} published on {host_ip or 'every interface'}"


def test_publishing_beyond_loopback_is_one_deliberate_setting(raw_compose, example_env):
    opened = interpolate(raw_compose, {**example_env, "MPC_FACTORY_PUBLISH_ADDRESS": "0.0.0.0"})
    addresses = {host_ip for service in opened["services"].values() for host_ip, _ in published(service)}
    assert addresses == {"0.0.0.0"}
    assert "MPC_FACTORY_PUBLISH_ADDRESS" in ENV_EXAMPLE.read_text()  # documented where it is set
    assert "MPC_FACTORY_PUBLISH_ADDRESS" in (ROOT / "docs" / "reliability.md").read_text()


def test_the_dask_scheduler_is_not_published(raw_compose, example_env):
    opened = interpolate(raw_compose, {**example_env, "MPC_FACTORY_PUBLISH_ADDRESS": "0.0.0.0"})
    for name, service in opened["services"].items():
        assert ds.DASK_SCHEDULER_PORT not in published_targets(service), (
            f"{name} publishes the Dask scheduler: whoever reaches it runs code on the workers"
        )


CREDENTIALS = {
    "postgres": ("POSTGRES_USER", "POSTGRES_PASSWORD"),
    "prefect-server": ("PREFECT_SERVER_API_AUTH_STRING",),
    "runner": ("PREFECT_API_AUTH_STRING",),
    "dask-worker": ("PREFECT_API_AUTH_STRING",),
}


def test_credentials_come_only_from_the_uncommitted_env_file(raw_compose, example_env):
    for name, keys in CREDENTIALS.items():
        raw = env(raw_compose["services"][name])
        for key in keys:
            assert re.fullmatch(r"\$\{[A-Z_]+:\?[^}]+\}", raw[key] or ""), (
                f"{name}: {key} must be a required variable of .env, got {raw[key]!r}"
            )
    required = set(re.findall(r"\$\{([A-Z_]+):\?", COMPOSE_FILE.read_text()))
    assert required <= set(example_env), f".env.example lacks {required - set(example_env)}"
    for variable in required:  # compose refuses to start without each of them
        with pytest.raises(MissingVariable, match=variable):
            interpolate(raw_compose, {k: v for k, v in example_env.items() if k != variable})
    # The database URL is built from the same variables, never a literal password.
    url = env(raw_compose["services"]["prefect-server"])["PREFECT_API_DATABASE_CONNECTION_URL"]
    assert "${POSTGRES_PASSWORD}" in url and "prefect:prefect@" not in COMPOSE_FILE.read_text()
    if shutil.which("git") and (ROOT / ".git").exists():
        ignored = subprocess.run(["git", "check-ignore", "-q", ".env"], cwd=ROOT)
        assert ignored.returncode == 0, ".env must be git-ignored"
        tracked = subprocess.run(
            ["git", "ls-files", ".env", ".env.example"], cwd=ROOT, capture_output=True, text=True
        ).stdout.split()
        assert ".env" not in tracked
    dockerignored = {line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()}
    assert ".env" in dockerignored, "credentials must not be baked into the image"


def test_the_prefect_api_asks_for_basic_auth(services):
    from prefect.settings import PREFECT_API_AUTH_STRING, PREFECT_SERVER_API_AUTH_STRING

    # The variable names compose sets are the settings of the installed Prefect.
    assert PREFECT_SERVER_API_AUTH_STRING.name == "PREFECT_SERVER_API_AUTH_STRING"
    assert PREFECT_API_AUTH_STRING.name == "PREFECT_API_AUTH_STRING"
    secret = env(services["prefect-server"])["PREFECT_SERVER_API_AUTH_STRING"]
    user, _, password = secret.partition(":")
    assert user and password, "the auth string is user:password"
    for name, service in services.items():
        if "PREFECT_API_URL" in env(service):
            assert env(service).get("PREFECT_API_AUTH_STRING") == secret, (
                f"{name} talks to the API without its basic-auth string"
            )
    # The healthcheck uses the one path the server leaves open to probes.
    probe = " ".join(services["prefect-server"]["healthcheck"]["test"])
    assert "/api/health" in probe


def test_the_dashboard_accepts_websockets_from_its_own_origin_only(raw_compose, example_env, services):
    tokens = command(services["dashboard"])
    origins = [tokens[i + 1] for i, token in enumerate(tokens) if token == "--allow-websocket-origin"]
    port = ds.DASHBOARD_PORT
    assert origins and "*" not in origins
    assert set(origins) == {f"localhost:{port}", f"127.0.0.1:{port}"}, origins
    # Opened to a host name, the origin follows the one setting.
    opened = interpolate(raw_compose, {**example_env, "MPC_FACTORY_DASHBOARD_ORIGIN": f"factory.example:{port}"})
    assert f"factory.example:{port}" in command(opened["services"]["dashboard"])


def test_the_stack_refuses_the_placeholder_credentials_of_the_example_file(services, example_env):
    """`cp .env.example .env` then `docker compose up`: every service waits for the
    credentials check (directly or through what it depends on), and the check, run as
    the service runs it with the example's values, refuses them in one line each."""
    import sys

    from flows.credentials import CREDENTIALS, PLACEHOLDER_MARK

    check = services["credentials-check"]
    assert command(check) == ["python", "-m", "flows.credentials"]

    def waits_for_check(name: str, seen=()) -> bool:
        depends = services[name].get("depends_on") or {}
        if isinstance(depends, list):
            depends = {dependency: {} for dependency in depends}
        if depends.get("credentials-check", {}).get("condition") == "service_completed_successfully":
            return True
        return any(waits_for_check(d, (*seen, name)) for d in depends if d not in seen)

    for name in services:
        if name != "credentials-check":
            assert waits_for_check(name), f"{name} starts without the credentials check"
    for name in CREDENTIALS:
        assert PLACEHOLDER_MARK in example_env[name], f".env.example's {name} is not a placeholder the check knows"

    def run(environment):
        return subprocess.run(
            [sys.executable, *command(check)[1:]],
            env={**os.environ, **environment, "PYTHONPATH": str(ROOT)},
            capture_output=True,
            text=True,
            timeout=60,
        )

    refused = run(env(check))
    assert refused.returncode == 1
    lines = refused.stderr.strip().splitlines()
    assert len(lines) == 2 and all("still the placeholder of .env.example" in line for line in lines), lines
    assert "POSTGRES_PASSWORD" in lines[0] and "PREFECT_AUTH_STRING" in lines[1]
    short = run({"POSTGRES_PASSWORD": "secret", "PREFECT_AUTH_STRING": "admin:" + "b" * 32})
    assert short.returncode == 1 and "POSTGRES_PASSWORD: its secret must be at least 12" in short.stderr
    accepted = run({"POSTGRES_PASSWORD": "a" * 32, "PREFECT_AUTH_STRING": "admin:" + "b" * 32})
    assert accepted.returncode == 0, accepted.stderr
