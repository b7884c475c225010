"""Object stores that do not answer: a bounded connect and read timeout, configurable,
and one clear line instead of minutes at "planning"."""

import socket
import threading
import time

import pytest
from typer.testing import CliRunner

from flows.cli import app
from storage.store import S3_CONNECT_TIMEOUT_ENV, S3_READ_TIMEOUT_ENV, StoreError, TrajectoryStore, with_timeouts

CREDENTIALS = {"key": "testing", "secret": "testing"}


@pytest.fixture
def silent_endpoint():
    """An endpoint that accepts connections and never answers."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(64)
    held = []

    def accept():
        while True:
            try:
                held.append(server.accept()[0])
            except OSError:
                return

    threading.Thread(target=accept, daemon=True).start()
    yield f"http://127.0.0.1:{server.getsockname()[1]}"
    server.close()
    for connection in held:
        connection.close()


@pytest.fixture
def refusing_endpoint():
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nothing listens there any more
    return f"http://127.0.0.1:{port}"


def test_timeouts_are_bounded_by_default_and_given_options_win(monkeypatch):
    monkeypatch.delenv(S3_CONNECT_TIMEOUT_ENV, raising=False)
    monkeypatch.delenv(S3_READ_TIMEOUT_ENV, raising=False)
    config = with_timeouts("s3://b/c.zarr", {"anon": True})["config_kwargs"]
    assert (config["connect_timeout"], config["read_timeout"]) == (10.0, 30.0)
    monkeypatch.setenv(S3_READ_TIMEOUT_ENV, "2.5")
    assert with_timeouts("s3://b/c.zarr", None)["config_kwargs"]["read_timeout"] == 2.5
    given = {"config_kwargs": {"read_timeout": 7}}
    assert with_timeouts("s3://b/c.zarr", given)["config_kwargs"]["read_timeout"] == 7
    assert with_timeouts("/local/c.zarr", None) is None
    monkeypatch.setenv(S3_READ_TIMEOUT_ENV, "nan")
    with pytest.raises(ValueError, match=f"{S3_READ_TIMEOUT_ENV}: must be in"):
        with_timeouts("s3://b/c.zarr", None)


@pytest.mark.parametrize("kind", ["silent", "refusing"])
def test_an_object_store_that_does_not_answer_is_refused_in_seconds(
    kind, silent_endpoint, refusing_endpoint, monkeypatch
):
    monkeypatch.setenv(S3_CONNECT_TIMEOUT_ENV, "1")
    monkeypatch.setenv(S3_READ_TIMEOUT_ENV, "1")
    endpoint = silent_endpoint if kind == "silent" else refusing_endpoint
    options = {"client_kwargs": {"endpoint_url": endpoint}, **CREDENTIALS}
    started = time.monotonic()
    with pytest.raises(
        StoreError,
        match=r"store: s3://campaigns/c.zarr: the object store (did not answer|is "
        r"unreachable or silent).*connect timeout 1 s, read timeout 1 s",
    ):
        TrajectoryStore("s3://campaigns/c.zarr", options)
    assert time.monotonic() - started < 15


def test_the_generate_cli_says_so_in_one_line(silent_endpoint, tmp_path, monkeypatch):
    monkeypatch.setenv(S3_CONNECT_TIMEOUT_ENV, "1")
    monkeypatch.setenv(S3_READ_TIMEOUT_ENV, "1")
    config = tmp_path / "c.yaml"
    config.write_text(
        f"model: van_der_pol\nn_scenarios: 4\nseed: 0\nstore: s3://campaigns/c.zarr\n"
        f"storage_options: {{key: testing, secret: testing, client_kwargs: "
        f"{{endpoint_url: '{silent_endpoint}'}}}}\n"
    )
    started = time.monotonic()
    result = CliRunner().invoke(app, ["generate", "--config", str(config)])
    assert time.monotonic() - started < 15
    assert result.exit_code == 2, result.output
    line = result.stderr.strip()
    assert "\n" not in line and "the object store" in line and S3_READ_TIMEOUT_ENV in line
