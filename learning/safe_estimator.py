"""The estimator of an exported controller, loaded as data: exactly the types the
learners write, in exactly the skops nodes they are written as, nothing callable.

skops trusts every scikit-learn estimator by default (``FunctionTransformer``
included), and a prefix rule such as "anything under ``numpy.``" lets a file name
functions like ``numpy.testing._private.utils.runstring``.  So the raw ``schema.json``
of the file is read first (size-limited, before skops builds anything) and every node
in it, at any depth, must be one of :data:`ALLOWED_NODES`: a (skops loader, fully
qualified type) pair that some learner of :mod:`learning.learners` writes
(``tests/learning/test_safe_load.py`` fits every one of them and checks that this set is
exactly what they write, so it cannot drift).  No ``FunctionNode``, ``MethodNode``,
``PartialNode``, ``OperatorFuncNode`` or reduce node is on it: no function or callable
comes from a file.  skops's own audit runs after (it also reads a Generator's bit
generator name), then skops builds the object.

A forest's trees and a boosting model's predictors are then walked: sklearn traverses
them in compiled code without bounds checks, so a child index out of range, or one
pointing backwards (a loop), would read out of memory or never return.  Every internal
node's children must come after it and inside the tree, and its feature must exist.
"""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import skops.io
from sklearn.ensemble import HistGradientBoostingClassifier, RandomForestClassifier, RandomForestRegressor
from skops.io._protocol import PROTOCOL  # the format this skops writes; older loaders are not trusted

#: (skops loader, module.type) of every node the learners' estimators are written as.
ALLOWED_NODES = frozenset(
    {
        ("DictNode", "builtins.dict"),
        ("JsonNode", "builtins.str"),
        ("ListNode", "builtins.list"),
        ("TupleNode", "builtins.tuple"),
        ("TypeNode", "builtins.str"),
        ("NdArrayNode", "numpy.float64"),
        ("NdArrayNode", "numpy.int64"),
        ("NdArrayNode", "numpy.ndarray"),
        ("NdArrayNode", "numpy.uint64"),
        ("RandomStateNode", "numpy.random.mtrand.RandomState"),
        ("RandomGeneratorNode", "numpy.random._generator.Generator"),
        ("TreeNode", "sklearn.tree._tree.Tree"),
        ("LossNode", "sklearn._loss._loss.CyHalfBinomialLoss"),
        ("LossNode", "sklearn._loss._loss.CyHalfMultinomialLoss"),
        ("ObjectNode", "sklearn._loss.link.Interval"),
        ("ObjectNode", "sklearn._loss.link.LogitLink"),
        ("ObjectNode", "sklearn._loss.link.MultinomialLogit"),
        ("ObjectNode", "sklearn._loss.loss.HalfBinomialLoss"),
        ("ObjectNode", "sklearn._loss.loss.HalfMultinomialLoss"),
        ("ObjectNode", "sklearn.ensemble._forest.RandomForestClassifier"),
        ("ObjectNode", "sklearn.ensemble._forest.RandomForestRegressor"),
        ("ObjectNode", "sklearn.ensemble._hist_gradient_boosting.binning._BinMapper"),
        ("ObjectNode", "sklearn.ensemble._hist_gradient_boosting.gradient_boosting.HistGradientBoostingClassifier"),
        ("ObjectNode", "sklearn.ensemble._hist_gradient_boosting.predictor.TreePredictor"),
        ("ObjectNode", "sklearn.neural_network._multilayer_perceptron.MLPClassifier"),
        ("ObjectNode", "sklearn.neural_network._stochastic_optimizers.AdamOptimizer"),
        ("ObjectNode", "sklearn.pipeline.Pipeline"),
        ("ObjectNode", "sklearn.preprocessing._data.StandardScaler"),
        ("ObjectNode", "sklearn.preprocessing._label.LabelBinarizer"),
        ("ObjectNode", "sklearn.preprocessing._label.LabelEncoder"),
        ("ObjectNode", "sklearn.tree._classes.DecisionTreeClassifier"),
        ("ObjectNode", "sklearn.tree._classes.DecisionTreeRegressor"),
    }
)
ALLOWED_TYPES = frozenset(name for _, name in ALLOWED_NODES)
#: Bytes the members of model.skops may expand to, and members it may have.
MAX_EXPANDED = 1 << 30
MAX_MEMBERS = 100_000
TREE_LEAF = -1


class EstimatorRefused(ValueError):
    """model.skops holds something the exporter does not write (one line)."""


def node_types(state) -> set[tuple[str, str]]:
    """Every (loader, module.type) pair in a skops schema, at any depth (iteratively:
    a hostile file's nesting cannot exhaust the stack)."""
    found, pending = set(), [state]
    while pending:
        item = pending.pop()
        if isinstance(item, dict):
            if "__loader__" in item:
                found.add((str(item["__loader__"]), f"{item.get('__module__')}.{item.get('__class__')}"))
            pending.extend(item.values())
        elif isinstance(item, list):
            pending.extend(item)
    return found


def refused_nodes(pairs: set[tuple[str, str]]) -> list[tuple[str, str]]:
    """The pairs not allowed; a cached node is a reference back to an earlier allowed one."""
    return sorted(p for p in pairs if p not in ALLOWED_NODES and not (p[0] == "CachedNode" and p[1] in ALLOWED_TYPES))


def _schema(data: bytes) -> dict:
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            members = archive.infolist()
            if len(members) > MAX_MEMBERS or sum(m.file_size for m in members) > MAX_EXPANDED:
                raise EstimatorRefused(f"model.skops: expands beyond {MAX_MEMBERS} members or {MAX_EXPANDED} bytes")
            with archive.open("schema.json") as handle:
                schema = json.loads(handle.read(MAX_EXPANDED))
    except EstimatorRefused:
        raise
    except (zipfile.BadZipFile, KeyError, ValueError, OSError, RecursionError, EOFError) as error:
        raise EstimatorRefused(f"model.skops: not a readable skops file ({_first_line(error)})") from None
    if not isinstance(schema, dict) or schema.get("protocol") != PROTOCOL:
        found = schema.get("protocol") if isinstance(schema, dict) else None
        raise EstimatorRefused(f"model.skops: protocol must be {PROTOCOL} (this skops's), got {found!r}")
    return schema


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0] if text else ''}"[:300]


def load_estimator(data: bytes):
    """The estimator in skops bytes ``data``, refused in one line unless every node is allowed."""
    refused = refused_nodes(node_types(_schema(data)))
    if refused:
        named = ", ".join(f"{name} ({loader})" for loader, name in refused[:3])
        more = f" and {len(refused) - 3} more" if len(refused) > 3 else ""
        raise EstimatorRefused(
            f"model.skops: holds {named}{more}, not types the exporter writes; refused without loading it"
        )
    try:
        untrusted = skops.io.get_untrusted_types(data=data)
        extra = sorted(set(untrusted) - ALLOWED_TYPES)
        if extra:
            raise EstimatorRefused(f"model.skops: skops's audit finds {extra[0]}, not a type the exporter writes")
        estimator = skops.io.loads(data, trusted=untrusted)
    except EstimatorRefused:
        raise
    except Exception as error:  # noqa: BLE001 - a malformed file fails anywhere in skops; one line says so
        raise EstimatorRefused(f"model.skops: cannot be built ({_first_line(error)})") from None
    check_structure(estimator)
    return estimator


def check_structure(estimator) -> None:
    """Refuse a forest or boosting model whose trees sklearn's compiled code cannot walk safely."""
    if isinstance(estimator, (RandomForestClassifier, RandomForestRegressor)):
        trees = getattr(estimator, "estimators_", None)
        if not isinstance(trees, list) or not trees:
            raise EstimatorRefused("model.skops: a forest without fitted trees")
        for index, tree in enumerate(trees):
            _check_tree(tree.tree_, int(estimator.n_features_in_), f"tree {index}")
    elif isinstance(estimator, HistGradientBoostingClassifier):
        for iteration, predictors in enumerate(getattr(estimator, "_predictors", None) or [None]):
            for predictor in predictors or [None]:
                if predictor is None:
                    raise EstimatorRefused("model.skops: a boosting model without fitted predictors")
                _check_predictor(predictor.nodes, int(estimator.n_features_in_), f"iteration {iteration}")
        if np.any(np.asarray(estimator._bin_mapper.is_categorical_, dtype=bool)):
            raise EstimatorRefused("model.skops: categorical features are not what the exporter writes")


def _check_links(left, right, feature, leaf, n_features: int, where: str) -> None:
    count = len(left)
    index = np.arange(count)
    inner = ~leaf
    bad = inner & ((left <= index) | (left >= count) | (right <= index) | (right >= count))
    bad |= inner & ((feature < 0) | (feature >= n_features))
    if count == 0 or np.any(bad):
        raise EstimatorRefused(f"model.skops: {where} has a node whose children or feature are out of range")


def _check_tree(tree, n_features: int, where: str) -> None:
    left, right = np.asarray(tree.children_left), np.asarray(tree.children_right)
    if tree.n_features != n_features or len(left) != tree.node_count or len(right) != tree.node_count:
        raise EstimatorRefused(f"model.skops: {where} does not match the forest's {n_features} features")
    leaf = left == TREE_LEAF
    if np.any(leaf != (right == TREE_LEAF)):
        raise EstimatorRefused(f"model.skops: {where} has a node with one child")
    _check_links(left, right, np.asarray(tree.feature), leaf, n_features, where)
    if not np.all(np.isfinite(tree.value)) or not np.all(np.isfinite(np.asarray(tree.threshold)[~leaf])):
        raise EstimatorRefused(f"model.skops: {where} has non-finite thresholds or values")


def _check_predictor(nodes, n_features: int, where: str) -> None:
    leaf = np.asarray(nodes["is_leaf"], dtype=bool)
    left, right = np.asarray(nodes["left"], dtype=np.int64), np.asarray(nodes["right"], dtype=np.int64)
    _check_links(left, right, np.asarray(nodes["feature_idx"], dtype=np.int64), leaf, n_features, where)
    if np.any(np.asarray(nodes["is_categorical"], dtype=bool)) or not np.all(np.isfinite(nodes["value"])):
        raise EstimatorRefused(f"model.skops: {where} has categorical splits or non-finite values")
