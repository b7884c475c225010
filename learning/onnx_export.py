"""The policy as ONNX, for runtimes that take ONNX (skl2onnx writes it, onnxruntime runs it).

ONNX's tree ensembles compute in float32: the features are rounded to float32 as sklearn's
trees round them, but the leaf values are summed in float32, so an input differs from
sklearn's by float32 rounding (about 2^-24 times the trees' count times the largest input;
``ONNX_INPUT_TOLERANCE``), and a threshold rounded to the nearest float32 could, in principle,
send a feature that equals it exactly to the other side.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from sklearn.ensemble import RandomForestRegressor

from learning.learners import FittedController

# |u_ONNX - u_sklearn| on the reactor's forests (inputs ~0.05..0.45, tens of trees): float32 sums.
ONNX_INPUT_TOLERANCE = 1e-6


def checked_bytes(path: str | Path, sha256: str | None) -> bytes:
    """The file's content, refused unless its SHA-256 is the one recorded at export."""
    path = Path(path)
    content = path.read_bytes() if path.is_file() else b""
    if sha256 is None or hashlib.sha256(content).hexdigest() != sha256:
        raise ValueError(f"{path.name}: its SHA-256 differs from the one recorded at export; refusing to load it")
    return content


def export_onnx(controller: FittedController, path: str | Path) -> str:
    """Write the controller's forest as ONNX (one float32 input "features" (B, F), one output);
    returns the file's SHA-256."""
    from skl2onnx import to_onnx  # imports onnx and protobuf: only where ONNX is written

    forest = controller.estimator
    if not isinstance(forest, RandomForestRegressor):
        raise ValueError(f"policy: the ONNX export takes a RandomForestRegressor, got {type(forest).__name__}")
    model = to_onnx(
        forest,
        initial_types=[("features", _float_tensor(forest.n_features_in_))],
        final_types=[("variable", _float_tensor(forest.n_outputs_))],  # (B, n_u), several inputs too
        target_opset={"": 17, "ai.onnx.ml": 3},
    )
    path = Path(path)
    path.write_bytes(model.SerializeToString())
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _float_tensor(width: int):
    from skl2onnx.common.data_types import FloatTensorType

    return FloatTensorType([None, int(width)])


class OnnxPolicy:
    """The ONNX policy through onnxruntime, the controller's clip to U after it: features
    (B, F) -> inputs (B, n_u).  The file is refused unless its SHA-256 is ``sha256``."""

    def __init__(self, path: str | Path, sha256: str, input_lower, input_upper):
        import onnxruntime

        content = checked_bytes(path, sha256)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = 1  # one scenario per call: a thread pool costs more than it gives
        self.session = onnxruntime.InferenceSession(content, options, providers=["CPUExecutionProvider"])
        self.input_name = self.session.get_inputs()[0].name
        self.input_lower = np.asarray(input_lower, dtype=float)
        self.input_upper = np.asarray(input_upper, dtype=float)

    def __call__(self, features: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(features, dtype=np.float32)
        prediction = self.session.run(None, {self.input_name: x})[0]
        u = np.asarray(prediction, dtype=float).reshape(x.shape[0], -1)
        return np.clip(u, self.input_lower, self.input_upper)
