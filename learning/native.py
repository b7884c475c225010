"""The whole deployable controller as one self-contained C library: no Python at run time.

:func:`export_native` writes, under a controller's directory,

* ``native/controller.h``: the interface, ``mpc_init``, ``mpc_step(y) -> u``, ``mpc_reset``
  (one controller per caller-provided block of ``mpc_controller_bytes()`` bytes);
* ``native/controller_casadi.c`` / ``.h``: the estimator's functions, CasADi's code generation of
  :func:`closed_loop.bounded_restart.restart_functions` (the EKF and its Levenberg-Marquardt
  MAP restarts, their rollouts split across control steps at a bounded number of chunks each);
* ``native/policy.c``: the forest as arrays of nodes (sklearn's float32 comparison kept exact:
  each threshold is the largest float32 not above sklearn's double one);
* ``native/controller.c``: the step, the same sequence of calls as
  :class:`~closed_loop.bounded_restart.BoundedRestartFilter` and the policy's sum over trees;
* ``native/libcontroller.so``: all of them built by gcc -O2;
* ``native/native.json``: the settings, sizes and the SHA-256 of every file above, which
  :class:`NativeController` checks before it loads the library (a changed file is refused).

:class:`PythonRuntime` is the same controller in Python (the filter's CasADi functions, the
forest through :class:`~learning.learners.ForestPredictor`): the C library's inputs equal its
own bit for bit.  :func:`bounded_runtime` is an exported directory's in Python, with its own
forest, at a bounded cost per step.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np
from sklearn.ensemble import RandomForestRegressor

from closed_loop.bounded_restart import BoundedRestart, BoundedRestartFilter
from closed_loop.controllers import Controller, Knowledge
from learning.controller_schema import FeatureMapField
from learning.export import controller_from_files
from learning.learners import FittedController
from learning.onnx_export import OnnxPolicy, checked_bytes, export_onnx
from learning.sealed_directory import read_sealed_directory
from optimal_control.compiled import compiler
from plants.model import PlantModel, get_model

NATIVE_FORMAT = 1
NATIVE_DIRECTORY = "native"
LIBRARY = "libcontroller.so"
C_FLAGS = ("-O2", "-shared", "-fPIC")
SOURCES = ("controller.c", "controller_casadi.c", "policy.c")
HEADERS = ("controller.h", "controller_casadi.h")
ONNX_POLICY = "policy.onnx"


def file_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _float32_at_most(threshold: np.ndarray) -> np.ndarray:
    """The largest float32 <= each double: for a float32 x, x <= t exactly when x <= this."""
    rounded = threshold.astype(np.float32)
    above = rounded.astype(np.float64) > threshold
    rounded[above] = np.nextafter(rounded[above], np.float32(-np.inf))
    return rounded


def forest_arrays(forest: RandomForestRegressor) -> dict[str, np.ndarray]:
    """The trees of a fitted regressor as flat arrays: per tree its first internal node and
    leaf; per internal node its feature, threshold and children (a child >= 0 is an internal
    node of the same tree, a child < 0 the leaf -child - 1); per leaf its values."""
    if not isinstance(forest, RandomForestRegressor):
        raise ValueError(f"policy: the C export takes a RandomForestRegressor, got {type(forest).__name__}")
    features, thresholds, left, right, values, roots, node_base, leaf_base = [], [], [], [], [], [], [], []
    nodes = leaves = 0
    for estimator in forest.estimators_:
        tree = estimator.tree_
        internal = tree.children_left >= 0
        local = np.cumsum(internal) - 1  # internal node -> its index among the tree's internal nodes
        leaf = np.cumsum(~internal) - 1
        encode = np.where(internal, local, -leaf - 1)
        node_base.append(nodes)
        leaf_base.append(leaves)
        roots.append(encode[0])
        features.append(tree.feature[internal])
        thresholds.append(_float32_at_most(tree.threshold[internal]))
        left.append(encode[tree.children_left[internal]])
        right.append(encode[tree.children_right[internal]])
        values.append(tree.value[~internal, :, 0])
        nodes, leaves = nodes + int(internal.sum()), leaves + int((~internal).sum())
    return {
        "roots": np.asarray(roots),
        "node_base": np.asarray(node_base),
        "leaf_base": np.asarray(leaf_base),
        "feature": np.concatenate(features),
        "threshold": np.concatenate(thresholds),
        "left": np.concatenate(left),
        "right": np.concatenate(right),
        "value": np.concatenate(values).reshape(-1),
        "n_features": np.asarray(forest.n_features_in_),
    }


def _c_array(c_type: str, name: str, values: np.ndarray, formatter) -> str:
    body = ",".join(formatter(v) for v in np.asarray(values).reshape(-1))
    return f"static const {c_type} {name}[{max(np.size(values), 1)}] = {{{body or '0'}}};\n"


def _double(value) -> str:
    return float(value).hex() if np.isfinite(value) else ("INFINITY" if value > 0 else "-INFINITY")


def policy_source(controller: FittedController) -> str:
    """``mpc_policy(features, u)``: the forest's mean over trees, clipped to U, as sklearn's."""
    arrays = forest_arrays(controller.estimator)
    index = (
        "int16_t"
        if max(int(np.abs(arrays[k]).max(initial=0)) for k in ("left", "right", "roots")) < 32767
        else "int32_t"
    )
    n_u, trees = controller.input_lower.size, arrays["roots"].size
    parts = [
        "/* The policy: a random forest as arrays of nodes, generated by learning/native.py. */\n",
        "#include <math.h>\n#include <stdint.h>\n\n",
        f"#define TREES {trees}\n#define N_U {n_u}\n#define N_F {arrays['n_features']}\n",
        _c_array(index, "roots", arrays["roots"], str),
        _c_array("int32_t", "node_base", arrays["node_base"], str),
        _c_array("int32_t", "leaf_base", arrays["leaf_base"], str),
        _c_array("uint8_t", "feature", arrays["feature"], str),
        _c_array("float", "threshold", arrays["threshold"], lambda v: f"{float(v).hex()}f"),
        _c_array(index, "left", arrays["left"], str),
        _c_array(index, "right", arrays["right"], str),
        _c_array("double", "value", arrays["value"], _double),
        _c_array("double", "u_lower", controller.input_lower, _double),
        _c_array("double", "u_upper", controller.input_upper, _double),
        _POLICY_FUNCTION,
    ]
    return "".join(parts)


_POLICY_FUNCTION = """
void mpc_policy(const double *features, double *u) {
  float x[N_F];
  double total[N_U] = {0};
  int i, t, j;
  for (i = 0; i < N_F; ++i) x[i] = (float)features[i]; /* sklearn's trees compare in float32 */
  for (t = 0; t < TREES; ++t) {
    const int32_t nb = node_base[t];
    int32_t n = roots[t];
    while (n >= 0) n = (x[feature[nb + n]] <= threshold[nb + n]) ? left[nb + n] : right[nb + n];
    for (j = 0; j < N_U; ++j) total[j] += value[(leaf_base[t] - n - 1) * N_U + j];
  }
  for (j = 0; j < N_U; ++j) u[j] = fmin(fmax(total[j] / TREES, u_lower[j]), u_upper[j]);
}
"""

_HEADER = """/* The deployable output feedback, generated by learning/native.py: no Python at run time.
   One controller lives in a caller-provided block of mpc_controller_bytes() bytes (8-byte aligned). */
#ifndef MPC_CONTROLLER_H
#define MPC_CONTROLLER_H
#ifdef __cplusplus
extern "C" {
#endif
#define MPC_N_Y $n_y
#define MPC_N_U $n_u
#define MPC_HORIZON $horizon
typedef struct mpc_controller mpc_controller;
unsigned long mpc_controller_bytes(void);
/* At the prior, k = 0.  Returns 0. */
int mpc_init(mpc_controller *c);
/* Forget the past: the next step is k = 0. */
void mpc_reset(mpc_controller *c);
/* Takes y_k (MPC_N_Y values), writes u_k (MPC_N_U values).  Returns 0, or 1 past the horizon. */
int mpc_step(mpc_controller *c, const double *y, double *u);
#ifdef __cplusplus
}
#endif
#endif
"""

_CONTROLLER = """/* The step of the deployable controller, generated by learning/native.py: the calls of
   closed_loop.bounded_restart.BoundedRestartFilter.step, in its order, then the policy. */
#include <math.h>
#include <string.h>
#include "controller.h"
#include "controller_casadi.h"

#define N_Z $n_z
#define N_F $n_f
#define ROWS $rows
#define CHUNK $chunk
#define BUDGET $budget
#define ANCHORS $anchors
#define POSTERIOR $posterior
#define MAX_ARG $max_arg
#define MAX_RES $max_res
#define MAX_IW $max_iw
#define MAX_W $max_w
#define CALL(f) f(c->arg, c->res, c->iw, c->w, 0)

void mpc_policy(const double *features, double *u);

$constants
/* A rollout's state: z_i, S_i = dz_i/dz_0, the residuals' squared norm, J'r and J'J. */
struct rollout { double z[N_Z], s[N_Z * N_Z], cost, g[N_Z], h[N_Z * N_Z]; };

struct mpc_controller {
  int k, anchor, order, have, chunks, reached;
  double z[N_Z], p[N_Z * N_Z], guess[N_Z], u_prev[MPC_N_U];
  double zb[N_Z], cb, gb[N_Z], hb[N_Z * N_Z], damping, nu, predicted, candidate[N_Z];
  /* Row i: y_i, u_i and u_(i-1), the input y_i is measured under (the middle of U at i = 0). */
  double outputs[ROWS * MPC_N_Y], inputs[ROWS * MPC_N_U], before[ROWS * MPC_N_U], masks[CHUNK * 2];
  struct rollout rollout, best_rollout, t;
  double tz[N_Z], tp[N_Z * N_Z], tcheck, tc, tg[N_Z], th[N_Z * N_Z], tnu, tpredicted, proposal[N_Z], accepted;
  const casadi_real *arg[MAX_ARG];
  casadi_real *res[MAX_RES];
  casadi_int iw[MAX_IW];
  casadi_real w[MAX_W];
};

unsigned long mpc_controller_bytes(void) { return sizeof(struct mpc_controller); }

void mpc_reset(mpc_controller *c) {
  memset(c, 0, sizeof(*c));
  memcpy(c->z, z_prior, sizeof(c->z));
  memcpy(c->p, p_prior, sizeof(c->p));
  memcpy(c->guess, z_prior, sizeof(c->guess));
  memcpy(c->before, u_before, MPC_N_U * sizeof(double));
  c->anchor = -1;
}

int mpc_init(mpc_controller *c) { mpc_reset(c); return 0; }

/* A result is taken where its check (the sum of its raw entries) is finite, as in Python. */
static void accept(mpc_controller *c) {
  if (isfinite(c->tcheck)) { memcpy(c->z, c->tz, sizeof(c->z)); memcpy(c->p, c->tp, sizeof(c->p)); }
}

static void fresh_rollout(struct rollout *r, const double *z0) {
  int i;
  memset(r, 0, sizeof(*r));
  memcpy(r->z, z0, sizeof(r->z));
  for (i = 0; i < N_Z; ++i) r->s[i * N_Z + i] = 1;
}

/* One chunk call, as BoundedRestartFilter._chunk: the residuals of the steps in [first, stop),
   z advanced over the steps before cutoff. */
static void chunk_call(mpc_controller *c, struct rollout *r, int start, int first, int stop, int cutoff) {
  int i;
  for (i = 0; i < CHUNK; ++i) {
    c->masks[2 * i] = start + i >= first && start + i < stop;
    c->masks[2 * i + 1] = start + i < cutoff;
  }
  c->arg[0] = r->z; c->arg[1] = r->s; c->arg[2] = &r->cost; c->arg[3] = r->g; c->arg[4] = r->h;
  c->arg[5] = c->outputs + start * MPC_N_Y; c->arg[6] = c->before + start * MPC_N_U;
  c->arg[7] = c->inputs + start * MPC_N_U; c->arg[8] = c->masks;
  c->res[0] = c->t.z; c->res[1] = c->t.s; c->res[2] = &c->t.cost; c->res[3] = c->t.g; c->res[4] = c->t.h;
  CALL(nat_map_chunk);
  memcpy(r, &c->t, sizeof(*r));
}

/* Integer arithmetic, as BoundedRestart's schedule. */
static int evaluation_chunks(int anchor) { return (anchor + 1 + CHUNK - 1) / CHUNK; }

static int evaluations_done(const mpc_controller *c) {
  return c->chunks == evaluations[c->order] * evaluation_chunks(c->anchor);
}

static void update(mpc_controller *c) {
  double have = c->have;
  c->arg[0] = c->zb; c->arg[1] = &c->cb; c->arg[2] = c->gb; c->arg[3] = c->hb; c->arg[4] = &c->damping;
  c->arg[5] = &c->nu; c->arg[6] = &c->predicted;
  c->arg[7] = c->candidate; c->arg[8] = &c->rollout.cost; c->arg[9] = c->rollout.g; c->arg[10] = c->rollout.h;
  c->arg[11] = &have;
  c->res[0] = c->tz; c->res[1] = &c->tc; c->res[2] = c->tg; c->res[3] = c->th; c->res[4] = &c->tcheck;
  c->res[5] = &c->tnu; c->res[6] = c->proposal; c->res[7] = &c->tpredicted; c->res[8] = &c->accepted;
  CALL(nat_map_update);
  if (c->accepted != 0) memcpy(&c->best_rollout, &c->rollout, sizeof(c->rollout));
  memcpy(c->zb, c->tz, sizeof(c->zb)); c->cb = c->tc; memcpy(c->gb, c->tg, sizeof(c->gb));
  memcpy(c->hb, c->th, sizeof(c->hb)); c->damping = c->tcheck; memcpy(c->candidate, c->proposal, sizeof(c->candidate));
  c->nu = c->tnu; c->predicted = c->tpredicted;
  c->have = 1;
  fresh_rollout(&c->rollout, c->candidate);
}

/* This step's share of the evaluations, as BoundedRestartFilter._evaluate. */
static void evaluate(mpc_controller *c) {
  int i, per = evaluation_chunks(c->anchor), now = evaluations[c->order] * per - c->chunks;
  if (now > BUDGET) now = BUDGET;
  for (i = 0; i < now; ++i) {
    int position = c->chunks % per;
    chunk_call(c, &c->rollout, position * CHUNK, 0, c->anchor + 1, c->anchor);
    c->chunks += 1;
    if (position == per - 1) update(c);
  }
}

static void restart_here(mpc_controller *c) {
  struct rollout *r = &c->best_rollout;
  c->arg[0] = r->z; c->arg[1] = r->s; c->arg[2] = c->zb; c->arg[3] = r->g; c->arg[4] = r->h;
  c->res[0] = c->tz; c->res[1] = c->tp; c->res[2] = &c->tcheck;
  CALL(nat_map_restart);
  if (isfinite(c->tcheck) && isfinite(c->cb)) {
    memcpy(c->z, c->tz, sizeof(c->z));
    if (POSTERIOR) memcpy(c->p, c->tp, sizeof(c->p));
    memcpy(c->guess, c->zb, sizeof(c->guess));
  }
  c->anchor = -1;
  c->have = 0;
}

/* The correction's share of this step, as BoundedRestartFilter._correct_towards. */
static void correct_towards(mpc_controller *c, int k) {
  int i;
  for (i = 0; i < BUDGET && c->reached != k; ++i) {
    chunk_call(c, &c->best_rollout, c->reached, c->anchor + 1, k, k);
    c->reached = c->reached + CHUNK < k ? c->reached + CHUNK : k;
  }
  if (c->reached == k) restart_here(c);
}

/* The anchor's position among the anchors, or -1 where k is none. */
static int anchor_order(int k) {
  int i;
  for (i = 0; i < ANCHORS; ++i) if (anchor_steps[i] == k) return i;
  return -1;
}

int mpc_step(mpc_controller *c, const double *y, double *u) {
  const int k = c->k;
  const double *before = u_before;
  double features[N_F], clock = k;
  int order;
  if (k > MPC_HORIZON) return 1;
  if (k > 0) {
    before = c->u_prev;
    memcpy(c->inputs + (k - 1) * MPC_N_U, c->u_prev, sizeof(c->u_prev));
    memcpy(c->before + k * MPC_N_U, c->u_prev, sizeof(c->u_prev));
    c->arg[0] = c->z; c->arg[1] = c->p; c->arg[2] = before;
    c->res[0] = c->tz; c->res[1] = c->tp; c->res[2] = &c->tcheck;
    CALL(nat_ekf_predict);
    accept(c);
  }
  if (c->anchor >= 0 && evaluations_done(c)) correct_towards(c, k);
  c->arg[0] = c->z; c->arg[1] = c->p; c->arg[2] = before; c->arg[3] = y;
  c->res[0] = c->tz; c->res[1] = c->tp; c->res[2] = &c->tcheck;
  CALL(nat_ekf_correct);
  accept(c);
  memcpy(c->outputs + k * MPC_N_Y, y, MPC_N_Y * sizeof(double));
  order = anchor_order(k);
  if (order >= 0) {
    c->anchor = k; c->order = order; c->have = 0; c->chunks = 0; c->reached = k;
    c->damping = DAMPING; c->nu = 2; c->predicted = 0;
    memset(c->zb, 0, sizeof(c->zb)); c->cb = 0; memset(c->gb, 0, sizeof(c->gb)); memset(c->hb, 0, sizeof(c->hb));
    c->arg[0] = c->guess; c->res[0] = c->candidate;
    CALL(nat_map_start);
    fresh_rollout(&c->rollout, c->candidate);
  }
  if (c->anchor >= 0 && !evaluations_done(c)) evaluate(c);
  c->arg[0] = c->z; c->arg[1] = &clock; c->res[0] = features;
  CALL(nat_features);
  mpc_policy(features, u);
  memcpy(c->u_prev, u, sizeof(c->u_prev));
  c->k = k + 1;
  return 0;
}
"""


def _constants_source(filter_: BoundedRestartFilter) -> str:
    constants, kalman = filter_.constants, filter_.kalman
    steps = np.asarray(kalman.anchor_steps or (-1,), dtype=int)
    return "".join(
        [
            f"#define DAMPING {_double(filter_.restart.damping)}\n",
            _c_array("double", "z_prior", constants.z_prior, _double),
            _c_array("double", "p_prior", constants.p_prior.T, _double),  # column-major, as CasADi's
            _c_array("double", "u_before", constants.u_before, _double),
            _c_array("int", "anchor_steps", steps, str),
            _c_array("int", "evaluations", np.asarray(filter_.restart.counts(steps.size)), str),
        ]
    )


def _generate_casadi(functions: dict[str, ca.Function], directory: Path) -> dict[str, int]:
    generator = ca.CodeGenerator("controller_casadi.c", {"with_header": True})
    for function in functions.values():
        generator.add(function)
    generator.generate(str(directory) + "/")
    return {
        "max_arg": max(f.sz_arg() for f in functions.values()),
        "max_res": max(f.sz_res() for f in functions.values()),
        "max_iw": max(f.sz_iw() for f in functions.values()) or 1,
        "max_w": max(f.sz_w() for f in functions.values()) or 1,
    }


def _substitute(template: str, values: dict) -> str:
    for name, value in sorted(values.items(), key=lambda item: -len(item[0])):
        template = template.replace(f"${name}", str(value))
    return template


def export_native(
    controller: FittedController,
    directory: str | Path,
    restart: BoundedRestart | None = None,
    *,
    horizon: int | None = None,
) -> dict:
    """Write the C library of ``controller`` (an ``estimate+clock`` forest policy) under
    ``directory/native/`` and build it with gcc; returns what ``native.json`` records."""
    feature_map, model_name = controller.feature_map, controller.model_name
    if feature_map is None or feature_map.name != "estimate+clock" or model_name is None:
        raise ValueError("controller: the C export takes a policy of the estimate+clock feature map with its plant")
    if controller.bins is not None:
        raise ValueError("controller: the C export does not snap inputs to classes (a PolicyDesign with classes)")
    cc = compiler()
    if cc is None:
        raise ValueError("CC: the C export needs a C compiler (gcc or cc on PATH)")
    model = get_model(model_name)
    filter_ = BoundedRestartFilter(model, feature_map.kalman, restart, horizon=horizon, compile=False)
    restart, kalman = filter_.restart, filter_.kalman  # where None, the design's restarts the default ends in time
    target = Path(directory) / NATIVE_DIRECTORY
    target.mkdir(parents=True, exist_ok=True)
    sizes = _generate_casadi(filter_.functions, target)
    values = {
        "n_y": model.n_y,
        "n_u": model.n_u,
        "n_z": model.n_x + model.n_w,
        "n_f": model.n_x + model.n_w + 1,
        "horizon": filter_.horizon,
        "rows": filter_.outputs.shape[0],
        "chunk": restart.chunk,
        "budget": restart.budget,
        "anchors": len(kalman.anchor_steps),
        "posterior": int(kalman.anchor_covariance == "posterior"),
        "constants": _constants_source(filter_),
        **sizes,
    }
    (target / "controller.h").write_text(_substitute(_HEADER, values))
    (target / "controller.c").write_text(_substitute(_CONTROLLER, values))
    (target / "policy.c").write_text(policy_source(controller))
    partial = target / f"{LIBRARY}.partial"
    subprocess.run(
        [cc, *C_FLAGS, *(str(target / name) for name in SOURCES), "-o", str(partial), "-lm"],
        check=True,
        capture_output=True,
    )
    partial.replace(target / LIBRARY)
    export_onnx(controller, target / ONNX_POLICY)
    files = [*HEADERS, *SOURCES, LIBRARY, ONNX_POLICY]
    description = {
        "format": NATIVE_FORMAT,
        "model": model_name,
        "n_y": model.n_y,
        "n_u": model.n_u,
        "kalman": kalman.describe(),
        "design_anchor_steps": list(feature_map.kalman.anchor_steps),
        "restart": restart.describe(),
        "horizon": filter_.horizon,
        "compiler": [Path(cc).name, *C_FLAGS],
        "library_bytes": (target / LIBRARY).stat().st_size,
        "forest": _forest_size(controller),
        "files": {name: file_digest(target / name) for name in files},
    }
    (target / "native.json").write_text(json.dumps(description, indent=2))
    return description


def _forest_size(controller: FittedController) -> dict:
    trees = getattr(controller.estimator, "estimators_", [])
    return {"trees": len(trees), "leaves": int(sum(tree.get_n_leaves() for tree in trees))}


def verified_files(directory: Path, description: dict, names) -> None:
    """Refuse a directory whose files differ from the SHA-256 digests its description records."""
    recorded = description.get("files", {})
    for name in names:
        checked_bytes(directory / name, recorded.get(name))


def read_description(directory: str | Path) -> dict:
    """``native.json`` of a controller directory, its format checked."""
    return _checked_description((Path(directory) / NATIVE_DIRECTORY / "native.json").read_bytes())


def _checked_description(text: bytes) -> dict:
    description = json.loads(text)
    if description.get("format") != NATIVE_FORMAT:
        raise ValueError(f"format: expected {NATIVE_FORMAT}, got {description.get('format')!r}")
    return description


def load_onnx_policy(directory: str | Path, controller: FittedController) -> OnnxPolicy:
    """The ONNX policy exported beside the C library, its digest checked."""
    target = Path(directory) / NATIVE_DIRECTORY
    digest = read_description(directory)["files"][ONNX_POLICY]
    return OnnxPolicy(target / ONNX_POLICY, digest, controller.input_lower, controller.input_upper)


class NativeController:
    """The exported C library through ctypes, one scenario: ``step(y) -> u``, ``reset()``.
    Every file's digest is checked against ``native.json`` before the library is loaded."""

    def __init__(self, directory: str | Path):
        target = Path(directory) / NATIVE_DIRECTORY
        self.description = read_description(directory)
        verified_files(target, self.description, [*HEADERS, *SOURCES])
        # The library is loaded from a private copy named by its digest, made from the very bytes
        # checked: the dynamic loader hands back an already loaded library of the same path, so a
        # re-exported directory would otherwise run the old one.
        content = checked_bytes(target / LIBRARY, self.description["files"].get(LIBRARY))
        self._copy = tempfile.TemporaryDirectory(prefix="mpc-native-")
        private = Path(self._copy.name) / f"controller-{self.description['files'][LIBRARY][:16]}.so"
        private.write_bytes(content)
        # The library's sizes, recorded at export: a user's module:attr plant need not be
        # imported (nor trusted) to step its C library; older exports name a registered plant.
        if "n_y" in self.description and "n_u" in self.description:
            self.n_y, self.n_u = int(self.description["n_y"]), int(self.description["n_u"])
        else:
            model = get_model(self.description["model"])
            self.n_y, self.n_u = model.n_y, model.n_u
        library = ctypes.CDLL(str(private))
        library.mpc_controller_bytes.restype = ctypes.c_ulong
        library.mpc_step.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        library.mpc_reset.argtypes = [ctypes.c_void_p]
        library.mpc_init.argtypes = [ctypes.c_void_p]
        self._library = library
        self._memory = (ctypes.c_double * (library.mpc_controller_bytes() // 8 + 1))()  # 8-byte aligned
        self._y = np.zeros(self.n_y)
        self._u = np.zeros(self.n_u)
        library.mpc_init(ctypes.addressof(self._memory))

    def reset(self) -> None:
        self._library.mpc_reset(ctypes.addressof(self._memory))

    def step(self, y) -> np.ndarray:
        self._y[:] = np.asarray(y, dtype=float).reshape(self.n_y)
        if self._library.mpc_step(ctypes.addressof(self._memory), self._y.ctypes.data, self._u.ctypes.data):
            raise ValueError("step: past the horizon the library was built for; reset it")
        return self._u.copy()


class PythonRuntime:
    """The same controller in Python: :class:`BoundedRestartFilter` and the fitted policy."""

    def __init__(
        self,
        controller: FittedController,
        restart: BoundedRestart | None = None,
        *,
        horizon: int | None = None,
        policy=None,
    ):
        feature_map, model_name = controller.feature_map, controller.model_name
        if feature_map is None or feature_map.name != "estimate+clock" or model_name is None:
            raise ValueError("controller: needs a policy of the estimate+clock feature map with its plant")
        self.filter = BoundedRestartFilter(get_model(model_name), feature_map.kalman, restart, horizon=horizon)
        self.policy = controller if policy is None else policy
        self.reset()

    def reset(self) -> None:
        self.filter.reset()
        self._u: np.ndarray | None = None

    def step(self, y) -> np.ndarray:
        features = self.filter.step(y, self._u)
        self._u = np.asarray(self.policy(features[None]), dtype=float).reshape(-1)
        return self._u.copy()


def bounded_runtime(directory: str | Path, *, trust_plant: str | None = None) -> PythonRuntime:
    """The exported controller in ``directory`` stepped in Python at a bounded cost per step:
    its MAP restarts run as its C library's do (``native/native.json``: the restarts kept, the
    evaluations, the budget, the horizon), its policy is its own forest (``model.skops``).
    ``OutputFeedback`` instead solves each restart by SciPy to convergence within one step,
    milliseconds at a late restart; this runtime trades that for a bounded worst step
    (docs/deployable.md).  ``trust_plant``: as for ``load_controller``."""
    files = read_sealed_directory(directory)  # one verified read for the controller and its schedule
    controller = controller_from_files(files, trust_plant=trust_plant)
    recorded = files.get(f"{NATIVE_DIRECTORY}/native.json")
    if recorded is None:
        raise ValueError(f"{NATIVE_DIRECTORY}/native.json: missing; the controller was exported without its C library")
    description = _checked_description(recorded)
    kalman = FeatureMapField(name="estimate+clock", M=0, kalman=description["kalman"]).settings()
    restart = BoundedRestart(**description["restart"])
    return PythonRuntime(controller.with_filter(kalman), restart, horizon=int(description["horizon"]))


class SteppedController(Controller):
    """Runtimes of one scenario each (:class:`NativeController`, :class:`PythonRuntime`, ...)
    as a closed-loop :class:`~closed_loop.controllers.Controller` of the batch: scenario j
    is stepped by ``runtimes[j]`` on its own outputs only."""

    def __init__(self, name: str, runtimes: list):
        self.name, self.runtimes, self.knows = name, runtimes, Knowledge()

    def start(self, model: PlantModel, horizon: int, batch: int) -> None:
        if batch != len(self.runtimes):
            raise ValueError(f"runtimes: need one per scenario ({batch}), got {len(self.runtimes)}")
        for runtime in self.runtimes:
            runtime.reset()

    def act(self, observation) -> np.ndarray:
        return np.stack([r.step(observation.y[j, -1]) for j, r in enumerate(self.runtimes)])
