"""The C library of the whole controller against its Python runtime, on whole closed loops."""

import shutil
import subprocess
from dataclasses import replace

import numpy as np
import pytest

from closed_loop.bounded_restart import BoundedRestart, BoundedRestartFilter, fitted_schedule
from closed_loop.controllers import simulate_controllers
from learning.native import LIBRARY, NATIVE_DIRECTORY, NativeController, PythonRuntime, SteppedController, export_native
from learning.native import _float32_at_most as float32_at_most
from optimal_control.compiled import compiler
from plants.sampling import draw_scenarios
from tests.learning.policies import HORIZON, KALMAN, synthetic_policy

RESTART = BoundedRestart(evaluations=6)
# 3 evaluations of 3 chunks (at 8), then 2 of 7 chunks (at 20) at 2 chunks per step, the last
# correction over two steps.
STRAINED = BoundedRestart(evaluations=(3, 2), chunk=3, budget=2)

pytestmark = pytest.mark.skipif(compiler() is None, reason="needs a C compiler")


@pytest.fixture(scope="module")
def exported(reactor, tmp_path_factory):
    controller = synthetic_policy(reactor)
    directory = tmp_path_factory.mktemp("controller")
    description = export_native(controller, directory, RESTART, horizon=HORIZON)
    return controller, directory, description


@pytest.mark.slow  # the export builds the C library and the Python runtime compiles its own
def test_c_library_steps_whole_closed_loops_as_the_python_runtime(reactor, exported):
    controller, directory, description = exported
    draws = draw_scenarios(reactor, 11, range(3))
    batch = len(draws.x0)
    runs = simulate_controllers(
        reactor,
        [
            SteppedController("c", [NativeController(directory) for _ in range(batch)]),
            SteppedController("python", [PythonRuntime(controller, RESTART, horizon=HORIZON) for _ in range(batch)]),
        ],
        draws.x0,
        draws.w,
        horizon=HORIZON,
    )
    u_c, u_python = runs["c"].u, runs["python"].u
    assert np.unique(u_python).size > 20  # the policy reads every feature: a wrong estimate would show
    np.testing.assert_allclose(u_c, u_python, rtol=0, atol=1e-9)
    assert description["library_bytes"] == (directory / NATIVE_DIRECTORY / LIBRARY).stat().st_size > 0


@pytest.mark.slow  # a second export
def test_c_library_resumes_split_rollouts_as_the_python_runtime(reactor, tmp_path):
    """Evaluations straddling steps and a correction over two steps (STRAINED): same inputs."""
    controller = synthetic_policy(reactor)
    export_native(controller, tmp_path, STRAINED, horizon=HORIZON)
    draws = draw_scenarios(reactor, 11, range(2))
    runtimes = {
        "c": [NativeController(tmp_path) for _ in draws.x0],
        "python": [PythonRuntime(controller, STRAINED, horizon=HORIZON) for _ in draws.x0],
    }
    controllers = [SteppedController(name, each) for name, each in runtimes.items()]
    runs = simulate_controllers(reactor, controllers, draws.x0, draws.w, horizon=HORIZON)
    assert np.array_equal(runs["c"].u, runs["python"].u)
    assert not np.array_equal(runtimes["python"][0].filter.guess, runtimes["python"][0].filter.constants.z_prior)


@pytest.mark.slow  # the export builds the C library and the Python runtime compiles its own
def test_the_restarts_move_the_estimate_to_the_map(reactor, exported):
    """Along a closed loop the restarts replace the filter's estimate (else the comparison above
    would not test them): the MAP's x_0 lands nearer the true one than the prior's centre."""
    controller, _, _ = exported
    draws = draw_scenarios(reactor, 11, range(1))
    runtime = PythonRuntime(controller, RESTART, horizon=HORIZON)
    run = simulate_controllers(reactor, [SteppedController("python", [runtime])], draws.x0, draws.w, horizon=HORIZON)
    assert run["python"].u.shape == (1, HORIZON, 1)
    prior = runtime.filter.constants.z_prior[: reactor.n_x]
    restarted = runtime.filter.guess[: reactor.n_x]
    assert not np.array_equal(restarted, prior)
    assert np.abs(restarted - draws.x0[0]).sum() < np.abs(prior - draws.x0[0]).sum()


@pytest.mark.slow  # the export builds the C library and the Python runtime compiles its own
def test_a_c_program_steps_the_library_without_python(reactor, exported, tmp_path):
    """The header and the library are all a C program needs: it steps the controller on
    given outputs and prints the inputs the ctypes runtime gives for the same outputs."""
    _, directory, _ = exported
    native = directory / NATIVE_DIRECTORY
    program = tmp_path / "main.c"
    program.write_text(
        '#include <stdio.h>\n#include <stdlib.h>\n#include "controller.h"\n'
        "int main(void) { double y, u; int k; mpc_controller *c = malloc(mpc_controller_bytes());\n"
        "  mpc_init(c);\n"
        '  for (k = 0; k < MPC_HORIZON; ++k) { y = 0.1 + 0.001 * k; mpc_step(c, &y, &u); printf("%a\\n", u); }\n'
        "  return 0; }\n"
    )
    subprocess.run(
        [compiler(), str(program), f"-I{native}", str(native / LIBRARY), "-o", str(tmp_path / "main"), "-lm"],
        check=True,
    )
    printed = subprocess.run([str(tmp_path / "main")], check=True, capture_output=True, text=True).stdout.split()
    runtime = NativeController(directory)
    expected = [runtime.step([0.1 + 0.001 * k])[0] for k in range(HORIZON)]
    assert [float.fromhex(v) for v in printed] == expected


@pytest.mark.slow  # a timer program built against the library
def test_steps_timed_in_c_from_a_restored_state_give_the_closed_loops_inputs(reactor, exported):
    """Each step run three times from its saved state: the inputs are the closed loop's (the
    state is all in the caller's block, so a replay changes nothing), the least CPU time of
    the runs is no more than the first's, and restart steps cost more than plain ones."""
    from learning.native_timing import time_steps_in_c

    controller, directory, _ = exported
    draws = draw_scenarios(reactor, 11, range(2))
    runs = simulate_controllers(
        reactor,
        [SteppedController("c", [NativeController(directory) for _ in draws.x0])],
        draws.x0,
        draws.w,
        horizon=HORIZON,
    )
    times = time_steps_in_c(directory, runs["c"].y[:, :HORIZON], repeats=3)
    assert np.array_equal(times.u, runs["c"].u)
    assert np.all(times.least_cpu <= times.cpu) and np.all(times.least_cpu > 0)
    restart = times.least_cpu[:, KALMAN.anchor_steps[0]]
    assert np.all(restart > 2 * np.median(times.least_cpu))
    assert times.summary()["repeats"] == 3
    with pytest.raises(ValueError, match="repeats: must be an integer >= 1, got 0"):
        time_steps_in_c(directory, runs["c"].y[:, :HORIZON], repeats=0)


@pytest.mark.slow
@pytest.mark.parametrize("name", [LIBRARY, "controller.c", "policy.c", "policy.onnx"])
def test_a_changed_file_is_refused(exported, tmp_path, name):
    _, directory, _ = exported
    copy = tmp_path / "copy"
    shutil.copytree(directory, copy)
    path = copy / NATIVE_DIRECTORY / name
    content = bytearray(path.read_bytes())
    content[len(content) // 2] ^= 0xFF
    path.write_bytes(bytes(content))
    if name == "policy.onnx":
        from learning.native import load_onnx_policy

        with pytest.raises(ValueError, match="policy.onnx: its SHA-256 differs"):
            load_onnx_policy(copy, exported[0])
    else:
        from learning.native_timing import time_steps_in_c

        with pytest.raises(ValueError, match=f"{name}: its SHA-256 differs"):
            NativeController(copy)
        with pytest.raises(ValueError, match=f"{name}: its SHA-256 differs"):  # nor timed
            time_steps_in_c(copy, np.zeros((1, HORIZON, 1)))


def test_float32_thresholds_keep_sklearns_comparison():
    """For a float32 x, x <= t (a double) exactly when x <= the largest float32 <= t."""
    rng = np.random.default_rng(3)
    thresholds = rng.normal(size=2000)
    x = thresholds.astype(np.float32)
    x = np.concatenate([x, np.nextafter(x, np.float32(np.inf)), np.nextafter(x, np.float32(-np.inf))])
    t = np.tile(thresholds, 3)
    rounded = np.tile(float32_at_most(thresholds), 3)
    np.testing.assert_array_equal(x.astype(np.float64) <= t, x <= rounded)
    assert (rounded.astype(np.float64) <= t).all()


def test_a_restart_longer_than_the_gap_between_anchors_is_refused(reactor):
    with pytest.raises(
        ValueError,
        match="budget: the restart at step 8 must end by step 19, before the next anchor, and 12 evaluations "
        "of 1 chunks at 1 chunks per step end at step 21; budget >= 2 ends it in time",
    ):
        BoundedRestartFilter(reactor, KALMAN, BoundedRestart(evaluations=12, budget=1), horizon=HORIZON)
    with pytest.raises(ValueError, match="budget: the restart at step 20 must end by step 39, before the last step"):
        BoundedRestartFilter(
            reactor, replace(KALMAN, anchor_steps=(20,)), BoundedRestart(evaluations=20, budget=1), horizon=HORIZON
        )
    # Anchors past the horizon never start: nothing to refuse.
    BoundedRestartFilter(reactor, KALMAN, BoundedRestart(evaluations=2, budget=1), horizon=8)
    # The default is fitted instead: it keeps its budget and the restarts that budget ends in time.
    assert fitted_schedule(KALMAN, BoundedRestart(evaluations=12, budget=2), HORIZON) == KALMAN
    # At 1 chunk a step the restart at 8 ends at 21, past the anchor at 20, which is skipped.
    assert fitted_schedule(KALMAN, BoundedRestart(evaluations=12, budget=1), HORIZON).anchor_steps == (8,)
    default = BoundedRestartFilter(reactor, KALMAN, horizon=HORIZON)
    assert default.restart == BoundedRestart()
    assert default.kalman == fitted_schedule(KALMAN, BoundedRestart(), HORIZON)
    with pytest.raises(ValueError, match="evaluations: must be an integer >= 2"):
        BoundedRestart(evaluations=1)


def test_the_default_schedule_keeps_the_deployable_restarts_it_ends_in_time_on_the_reactor():
    """The deployable's restarts (15, 20, 30, 40, 60, 80, 160) at the default's 2 chunks a step:
    each kept restart ends before the next kept anchor and the horizon's last step."""
    from learning.learners import DEPLOYABLE_KALMAN

    fitted = fitted_schedule(DEPLOYABLE_KALMAN, BoundedRestart(), 250)
    assert fitted.anchor_steps == (15, 30, 60, 160)
    ends = [BoundedRestart().restart_step(a, i) for i, a in enumerate(fitted.anchor_steps)]
    assert all(end < following for end, following in zip(ends, [*fitted.anchor_steps[1:], 250], strict=True))
    assert fitted_schedule(DEPLOYABLE_KALMAN, BoundedRestart(budget=6), 250) == DEPLOYABLE_KALMAN


def test_a_budget_no_correction_can_catch_up_with_is_refused(reactor):
    """At one chunk of one step per control step the correction gains nothing on the new step;
    an anchor one step before the last leaves no step to restart at, whatever the budget."""
    with pytest.raises(ValueError, match="9 chunks at 1 chunks per step never end; budget >= 3 ends it in time"):
        BoundedRestartFilter(reactor, KALMAN, BoundedRestart(evaluations=2, chunk=1, budget=1), horizon=HORIZON)
    with pytest.raises(ValueError, match="before the last step, .* no budget ends it in time"):
        BoundedRestartFilter(reactor, replace(KALMAN, anchor_steps=(39,)), RESTART, horizon=HORIZON)


class CountedCalls:
    def __init__(self, function):
        self.function, self.calls = function, 0

    def call(self, arguments):
        self.calls += 1
        return self.function.call(arguments)


@pytest.mark.parametrize("restart", [RESTART, STRAINED], ids=["default", "strained"])
def test_no_control_step_makes_more_chunk_calls_than_the_budget(reactor, restart):
    """Over a closed loop with restarts, each step's chunk calls are the schedule's, at most
    the budget, and each restart replaces the estimate at the schedule's step."""
    controller = synthetic_policy(reactor)
    runtime = PythonRuntime(controller, restart, horizon=HORIZON)
    counted = runtime.filter.functions["nat_map_chunk"] = CountedCalls(runtime.filter.functions["nat_map_chunk"])
    restarts, calls, step = [], [], runtime.step
    restart_here = runtime.filter._restart_here
    runtime.filter._restart_here = lambda: (restarts.append(runtime.filter.k), restart_here())[-1]

    def counted_step(y):
        before = counted.calls
        u = step(y)
        calls.append(counted.calls - before)
        return u

    runtime.step = counted_step
    draws = draw_scenarios(reactor, 11, range(1))
    simulate_controllers(reactor, [SteppedController("python", [runtime])], draws.x0, draws.w, horizon=HORIZON)
    anchors = list(enumerate(KALMAN.anchor_steps))
    expected = [sum(restart.chunks_at(a, k, order) for order, a in anchors) for k in range(HORIZON)]
    assert calls == expected and max(calls) <= restart.budget
    assert restarts == [restart.restart_step(a, order) for order, a in anchors]
    if restart is STRAINED:  # an evaluation straddles steps and the correction takes two
        assert restart.chunks_at(20, restart.restart_step(20, 1) - 1, 1) > 0
        # each restart makes its own count of evaluations: 3 of 3 chunks at 8, 2 of 7 at 20
        assert [restart.evaluation_steps(8, 0), restart.evaluation_steps(20, 1)] == [5, 7]
        assert sum(restart.chunks_at(8, k, 0) for k in range(8, 13)) == 3 * 3
        assert sum(restart.chunks_at(20, k, 1) for k in range(20, 27)) == 2 * 7


@pytest.mark.slow  # builds a library, runs four runtimes on three closed loops
def test_the_benchmark_runs_in_its_smoke_mode():
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "native_step.py"
    done = subprocess.run([sys.executable, str(script), "--smoke"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "C library" in done.stdout and "max |u_C - u_Python| = 0" in done.stdout


@pytest.mark.slow  # a second export
def test_a_library_exported_again_into_the_same_directory_is_the_one_loaded(reactor, exported, tmp_path):
    """The dynamic loader keeps a loaded library by its path: the runtime must load the new file."""
    _, directory, _ = exported
    copy = tmp_path / "copy"
    shutil.copytree(directory, copy)
    outputs = [[0.1 + 0.001 * k] for k in range(HORIZON)]
    old = NativeController(copy)
    before = [old.step(y)[0] for y in outputs]
    other = synthetic_policy(reactor, seed=1)
    export_native(other, copy, RESTART, horizon=HORIZON)
    new, python = NativeController(copy), PythonRuntime(other, RESTART, horizon=HORIZON)
    after = [new.step(y)[0] for y in outputs]
    assert after == [python.step(y)[0] for y in outputs] and after != before


def _map_cost(anchor, y, u, z0) -> float:
    """MapAnchor's objective at z0 as a sum of squares (SciPy's cost is half of it)."""
    return 2 * anchor.cost(z0, y, u)


@pytest.mark.slow  # compiles the filter's functions and SciPy's rollout
def test_the_bounded_restart_reaches_scipys_map_from_the_prior(reactor):
    """Issue 25's diagnosis, on three loops under a varying input: from the prior, at the anchor
    20 (the first restart, the hardest), the Levenberg-Marquardt of the C library reaches the
    cost of SciPy's trust-region solve (30 evaluations each) to 1 %."""
    from closed_loop.controllers import OpenLoopReplay
    from closed_loop.estimation import ExtendedKalmanFilter, MapAnchor

    draws, anchor_step = draw_scenarios(reactor, 11, range(3)), 20
    low, high = np.asarray(reactor.input_lower), np.asarray(reactor.input_upper)
    wave = low + (high - low) * (0.5 + 0.4 * np.sin(np.arange(HORIZON) / 4))[:, None]
    inputs = np.broadcast_to(wave, (3, HORIZON, reactor.n_u)).copy()
    run = simulate_controllers(reactor, [OpenLoopReplay("wave", inputs)], draws.x0, draws.w, horizon=HORIZON)["wave"]
    anchor = MapAnchor(ExtendedKalmanFilter(reactor, replace(KALMAN, anchor_steps=(anchor_step,))))
    restart = BoundedRestart(evaluations=30, budget=1000)
    bounded = BoundedRestartFilter(reactor, KALMAN, restart, horizon=HORIZON)
    for j in range(3):
        y, u = run.y[j, : anchor_step + 1], run.u[j, :anchor_step]
        scipy = _map_cost(anchor, y, u, anchor.solve(y, u, anchor.kalman.z_prior)[0])
        bounded.reset()
        bounded.outputs[: anchor_step + 1], bounded.inputs[:anchor_step], bounded.before[1 : anchor_step + 1] = y, u, u
        bounded._begin(anchor_step)
        while not bounded._evaluations_done():
            bounded._evaluate()
        reached = float(bounded.best[1].item())
        assert reached <= 1.01 * scipy
        assert reached == pytest.approx(_map_cost(anchor, y, u, bounded.best[0].reshape(-1)), rel=1e-9)


@pytest.mark.slow  # the export
def test_the_c_library_steps_without_importing_its_plant(exported, tmp_path):
    """native.json records the library's sizes: a plant that is not registered here (a user's
    module:attr, untrusted) does not stop its C library from loading and stepping."""
    import json

    _, directory, _ = exported
    copy = tmp_path / "copy"
    shutil.copytree(directory, copy)
    recorded = copy / NATIVE_DIRECTORY / "native.json"
    description = json.loads(recorded.read_text())
    recorded.write_text(json.dumps({**description, "model": "someones_plant_not_registered_here"}))
    steps = [[0.1 + 0.001 * k] for k in range(HORIZON)]
    original, moved = NativeController(directory), NativeController(copy)
    assert [moved.step(y)[0] for y in steps] == [original.step(y)[0] for y in steps]
