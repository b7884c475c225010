"""Random mutations of every file of a small exported controller (issue 28, item 1):
byte flips, truncations, JSON field edits and replaced files, with the manifest left as it
was or rewritten to match (as a tamperer would).  No mutation executes code or writes
outside the temp dir (an audit hook watches), and each ends in a one-line ValueError or
a controller whose inputs are finite and inside its bounds (the plant's, when it names one)."""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from learning.export import OutputFeedback, load_controller
from learning.sealed_directory import DirectoryRefused, seal_directory
from plants.model import get_model

FILES = ("controller.json", "model.skops", "manifest.json")
WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC
FORBIDDEN = {"exec", "os.system", "subprocess.Popen", "os.posix_spawn", "os.exec", "os.fork", "ctypes.dlopen"}


class Watch:
    """Audit events while a load runs: code executed, processes started, files written (compile
    is not watched: numpy parses every .npy header with ast.literal_eval)."""

    armed = False
    allowed_root = ""
    seen: list[str] = []

    @classmethod
    def hook(cls, event: str, args) -> None:
        if not cls.armed:
            return
        if event in FORBIDDEN:
            cls.seen.append(event)
        elif event == "open" and len(args) >= 3:
            path, mode, flags = args[0], args[1], args[2]
            writes = (isinstance(mode, str) and any(c in mode for c in "wax+")) or (
                isinstance(flags, int) and flags & WRITE_FLAGS
            )
            if writes and not str(path).startswith(cls.allowed_root):
                cls.seen.append(f"write {path}")


sys.addaudithook(Watch.hook)  # an audit hook cannot be removed; it is idle unless armed

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**12), 10**12) | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=6,
)
mutations = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10**9), st.integers(1, 255)),
    st.tuples(st.just("truncate"), st.floats(0, 1)),
    st.tuples(st.just("edit"), st.lists(st.text(max_size=12), min_size=1, max_size=2), json_values),
    st.tuples(
        st.just("replace"), st.sampled_from(["random", "empty", "other", "symlink", "fifo"]), st.binary(max_size=64)
    ),
)


def _edit(data: bytes, path: list[str], value) -> bytes:
    """Set a (possibly new) field at ``path`` of the JSON document, keys taken from the
    document where the path names an index into its keys."""
    document = json.loads(data)
    target = document
    for depth, key in enumerate(path):
        if not isinstance(target, dict):
            break
        keys = sorted(target)
        name = keys[len(key) % len(keys)] if keys and key.isdigit() else key
        if depth == len(path) - 1 or not isinstance(target.get(name), dict):
            target[name] = value
            break
        target = target[name]
    return json.dumps(document).encode()


def _mutate(directory: Path, name: str, mutation, other: Path) -> None:
    path = directory / name
    data = path.read_bytes()
    kind = mutation[0]
    if kind == "flip" and data:
        position = mutation[1] % len(data)
        data = data[:position] + bytes([data[position] ^ mutation[2]]) + data[position + 1 :]
    elif kind == "truncate":
        data = data[: int(len(data) * mutation[1])]
    elif kind == "edit" and name.endswith(".json"):
        data = _edit(data, mutation[1], mutation[2])
    elif kind == "replace":
        path.unlink()
        if mutation[1] == "symlink":
            os.symlink("/dev/zero", path)
            return
        if mutation[1] == "fifo":
            os.mkfifo(path)
            return
        data = {"random": mutation[2], "empty": b"", "other": (other / name).read_bytes()}[mutation[1]]
    path.write_bytes(data)


@pytest.fixture(scope="module")
def directories(tmp_path_factory, exported_reactor):
    """The reactor controller and, for "replaced by another controller's file", the same
    controller exported without naming its plant."""
    from learning.export import export_controller
    from tests.learning.conftest import tiny_reactor_controller

    other = export_controller(
        tiny_reactor_controller(model_name=None), tmp_path_factory.mktemp("other") / "ctl", output_names=["x2"], dt=0.5
    )
    load_controller(exported_reactor)  # every module a load imports is imported before the watch
    return exported_reactor, other


@pytest.mark.slow  # 60 loads: about 35 s on 2 loaded cores
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    name=st.sampled_from(FILES), mutation=mutations, reseal=st.booleans(), readings=st.lists(st.floats(), max_size=6)
)
def test_mutated_controller_directories_end_in_one_line_or_a_bounded_controller(
    directories, name, mutation, reseal, readings
):
    pristine, other = directories
    with tempfile.TemporaryDirectory() as scratch:
        directory = Path(scratch) / "ctl"
        shutil.copytree(pristine, directory)
        _mutate(directory, name, mutation, other)
        if reseal and name != "manifest.json":
            try:
                seal_directory(directory)
            except DirectoryRefused:
                pass  # a symlink or a FIFO cannot be sealed; the load refuses it all the same
        Watch.allowed_root, Watch.seen, Watch.armed = scratch, [], True
        try:
            controller = load_controller(directory)
        except ValueError as refused:
            message = str(refused)
            assert message and "\n" not in message, message
            event(f"refused: {message.split(':')[0]}")
            return
        finally:
            Watch.armed = False
            assert Watch.seen == [], Watch.seen
        lower, upper = controller.input_lower, controller.input_upper
        if controller.model_name is not None:
            plant = get_model(controller.model_name)
            np.testing.assert_array_equal(lower, plant.input_lower)
            np.testing.assert_array_equal(upper, plant.input_upper)
        event("loaded")
        runtime = OutputFeedback(controller)
        for y in [*readings, 0.1]:
            u = runtime.step(y)
            assert np.isfinite(u).all() and (u >= lower).all() and (u <= upper).all(), u


def test_the_watch_sees_code_run_and_files_written(tmp_path):
    Watch.allowed_root, Watch.seen, Watch.armed = str(tmp_path), [], True
    try:
        exec("x = 1")  # noqa: S102 - what the watch must see
        (tmp_path / "inside").write_text("fine")
        with tempfile.NamedTemporaryFile(dir=tmp_path.parent):
            pass
    finally:
        Watch.armed = False
    assert Watch.seen[0] == "exec" and len(Watch.seen) >= 2  # the temporary file beside tmp_path: a write
    assert all(e.startswith(f"write {tmp_path.parent}") and "inside" not in e for e in Watch.seen[1:]), Watch.seen
