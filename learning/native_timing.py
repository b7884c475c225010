"""The C library's time per step, measured in C: a small program replays recorded outputs
through ``mpc_step`` with ``clock_gettime`` around each call, so neither Python nor ctypes is in
the figure.  Each step can be run several times from the same controller state; the least CPU
time of those runs is the step's own work, without the interrupts and preemptions that a shared
machine adds (one interrupt is ten times a small plant's 2 µs step), which is what bounds the
worst step on a dedicated target."""

from __future__ import annotations

import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from learning.native import HEADERS, LIBRARY, NATIVE_DIRECTORY, SOURCES, read_description, verified_files
from learning.onnx_export import checked_bytes
from optimal_control.compiled import compiler

TIMER = r"""
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "controller.h"
/* argv: outputs file (B * steps * MPC_N_Y doubles), B, steps, nanoseconds file, inputs file, repeats.
   Each step is run `repeats` times from the same controller state (a copy of its memory restored
   before each run): the first run's wall and CPU time, and the least CPU time of the runs, which
   is the step's own work without the interrupts and preemptions a shared machine adds. */
static double seconds_between(struct timespec a, struct timespec b) {
  return (b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec);
}
int main(int argc, char **argv) {
  int b, k, j, r, batch = atoi(argv[2]), steps = atoi(argv[3]), repeats = argc > 6 ? atoi(argv[6]) : 1;
  size_t bytes = mpc_controller_bytes(), n = (size_t)batch * steps;
  double *y = malloc(sizeof(double) * n * MPC_N_Y), *u = malloc(sizeof(double) * n * MPC_N_U);
  double *ns = malloc(sizeof(double) * n * 3), least, cpu;
  mpc_controller *c = malloc(bytes), *saved = malloc(bytes);
  struct timespec t0, t1, c0, c1;
  FILE *f = fopen(argv[1], "rb");
  if (f == NULL || repeats < 1 || fread(y, sizeof(double), n * MPC_N_Y, f) != n * MPC_N_Y) return 2;
  fclose(f);
  mpc_init(c);
  for (b = 0; b < batch; ++b) {
    mpc_reset(c);
    for (k = 0; k < steps; ++k) {
      j = b * steps + k;
      if (repeats > 1) memcpy(saved, c, bytes);
      for (r = 0; r < repeats; ++r) {
        if (r > 0) memcpy(c, saved, bytes);
        clock_gettime(CLOCK_MONOTONIC, &t0);
        clock_gettime(CLOCK_THREAD_CPUTIME_ID, &c0);
        mpc_step(c, y + j * MPC_N_Y, u + j * MPC_N_U);
        clock_gettime(CLOCK_THREAD_CPUTIME_ID, &c1);
        clock_gettime(CLOCK_MONOTONIC, &t1);
        cpu = seconds_between(c0, c1);
        if (r == 0) {
          ns[j] = seconds_between(t0, t1);
          ns[n + j] = cpu;
          least = cpu;
        } else if (cpu < least) {
          least = cpu;
        }
      }
      ns[2 * n + j] = least;
    }
  }
  if ((f = fopen(argv[4], "wb")) == NULL) return 3;
  fwrite(ns, sizeof(double), n * 3, f); fclose(f);
  if ((f = fopen(argv[5], "wb")) == NULL) return 3;
  fwrite(u, sizeof(double), n * MPC_N_U, f); fclose(f);
  return 0;
}
"""


@dataclass(frozen=True)
class StepTimes:
    """Seconds of each step (B, N): ``wall`` and ``cpu`` of its first run, ``least_cpu`` the least
    CPU time of its ``repeats`` runs from the same state; ``u`` the inputs (B, N, n_u)."""

    wall: np.ndarray
    cpu: np.ndarray
    least_cpu: np.ndarray
    u: np.ndarray
    repeats: int

    def summary(self) -> dict:
        """Median and worst of the first runs' CPU time and of each step's least, in seconds."""
        return {
            "cpu_median_s": float(np.median(self.cpu)),
            "cpu_max_s": float(self.cpu.max()),
            "least_cpu_median_s": float(np.median(self.least_cpu)),
            "least_cpu_max_s": float(self.least_cpu.max()),
            "repeats": self.repeats,
        }


def time_steps_in_c(directory: str | Path, y: np.ndarray, repeats: int = 5) -> StepTimes:
    """Each ``mpc_step`` of the C library under ``directory/native`` (its files checked against
    ``native.json`` first) timed in C on the outputs y (B, N, n_y), every step run ``repeats``
    times from the same state (the inputs are those of one run: the step is deterministic)."""
    if isinstance(repeats, bool) or not isinstance(repeats, (int, np.integer)) or repeats < 1:
        raise ValueError(f"repeats: must be an integer >= 1, got {repeats!r}")
    native = Path(directory) / NATIVE_DIRECTORY
    description = read_description(directory)
    verified_files(native, description, [*HEADERS, *SOURCES])
    y = np.ascontiguousarray(y, dtype=float)
    batch, steps = y.shape[:2]
    with tempfile.TemporaryDirectory(prefix="mpc-timer-") as scratch:
        work = Path(scratch)
        # The timer links a private copy of the very bytes checked, as NativeController loads one.
        (work / LIBRARY).write_bytes(checked_bytes(native / LIBRARY, description["files"].get(LIBRARY)))
        for header in HEADERS:
            (work / header).write_bytes((native / header).read_bytes())
        (work / "timer.c").write_text(TIMER)
        program = work / "timer"
        cc = compiler() or "gcc"
        command = [cc, "-O2", str(work / "timer.c"), f"-I{work}", str(work / LIBRARY), "-o", str(program), "-lm"]
        subprocess.run(command, check=True, capture_output=True)
        y.tofile(work / "y.bin")
        files = [str(work / name) for name in ("y.bin", "ns.bin", "u.bin")]
        subprocess.run([str(program), files[0], str(batch), str(steps), *files[1:], str(repeats)], check=True)
        wall, cpu, least = np.fromfile(work / "ns.bin").reshape(3, batch, steps) * 1e-9
        u = np.fromfile(work / "u.bin").reshape(batch, steps, -1)
    return StepTimes(wall=wall, cpu=cpu, least_cpu=least, u=u, repeats=int(repeats))
