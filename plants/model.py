"""Plant models as data: names, CasADi dynamics, cost, bounds and the scenario distribution.

A model is a frozen description; nothing here builds a solver.  Adding a plant means
writing one module under ``plants/models/`` (or any importable module) that calls
:func:`register_model` on a :class:`PlantModel`; the registry finds it by name.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import math
import os
import pkgutil
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from plants.labels import Bins, InputBins, PerInputBins

# f(x, u, w) -> dx/dt ;  h(x, u, w) -> y ;  l(x_next, u, w) -> stage cost of one interval
Expression = Callable[[ca.SX, ca.SX, ca.SX], ca.SX]


@dataclass(frozen=True)
class PlantSizes:
    """How large the trade-off study (``mpc-factory reproduce``) is on one plant.

    ``n_q`` / ``n_v``: training and validation scenarios per scale; ``M``: the
    observation window; ``m_values``: the receding moves swept (each M + m <= N).
    The defaults are the paper's, sized for the reactor's N = 250.
    """

    quick_n_q: int = 200
    quick_n_v: int = 60
    paper_n_q: int = 500
    paper_n_v: int = 100
    M: int = 10
    m_values: tuple[int, ...] = (10, 50, 100, 150, 200)

    def __post_init__(self) -> None:
        for name in ("quick_n_q", "quick_n_v", "paper_n_q", "paper_n_v"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 2:
                raise ValueError(f"sizes.{name}: must be an integer >= 2, got {getattr(self, name)!r}")
        if not isinstance(self.M, int) or self.M < 0:
            raise ValueError(f"sizes.M: must be an integer >= 0, got {self.M!r}")
        if not self.m_values or any(not isinstance(m, int) or m < 1 for m in self.m_values):
            raise ValueError(f"sizes.m_values: must be integers >= 1, got {self.m_values!r}")

    def scenarios(self, scale: str) -> tuple[int, int]:
        """(n_q, n_v) of ``scale`` (quick or paper)."""
        if scale not in ("quick", "paper"):
            raise ValueError(f"scale: must be 'quick' or 'paper', got {scale!r}")
        return getattr(self, f"{scale}_n_q"), getattr(self, f"{scale}_n_v")


@dataclass(frozen=True, eq=False)
class PlantModel:
    """Everything the factory needs to know about one uncertain plant.

    ``stage_cost(x_next, u, w)`` is the paper's ``l(x_i, u_{i-1})``: the cost of the
    interval that ends in ``x_next`` under the input ``u`` held on it, so the horizon
    cost is ``sum_{i=1..N} l(x_i, u_{i-1})``.
    """

    name: str
    description: str
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    param_names: tuple[str, ...]
    dynamics: Expression
    output: Expression
    stage_cost: Expression
    input_lower: tuple[float, ...]
    input_upper: tuple[float, ...]
    x0_lower: tuple[float, ...]
    x0_upper: tuple[float, ...]
    w_nominal: tuple[float, ...]
    w_sigma: tuple[float, ...]
    dt: float
    horizon: int
    # Validity bounds on states: the NLP keeps its iterates inside them, and a
    # simulation that leaves them is flagged.  +-inf where the model has none.
    state_lower: tuple[float, ...] | None = None
    state_upper: tuple[float, ...] | None = None
    # Integrator substeps per sampling period, chosen per model and proven by the
    # model's tests against an independent stiff integrator.
    substeps: int = 1
    # Classes of the inputs for classifiers (paper eq. 18; a PerInputBins for several
    # inputs) where the optimum is bang-bang; None: the optimum is not, learners regress.
    input_bins: Bins | None = None
    # The trade-off study's sizes on this plant; None: the paper's scenario counts with
    # M and m spread over this plant's horizon.
    sizes: PlantSizes | None = None
    # How a reader sees the model: a display name and a unit per name of a state, input,
    # output or parameter, and for "time" and "cost" (the closed-loop cost J). A name
    # left out is shown as itself, without a unit.
    display_names: Mapping[str, str] = field(default_factory=dict)
    units: Mapping[str, str] = field(default_factory=dict)
    # Names of the input classes (input_bins' order), e.g. ("u_min", "interior", "u_max").
    class_names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        self._check_names_and_grid()
        self._check_vectors()
        self._check_parameters()
        self._check_presentation()
        self._check_expressions()
        self._check_bins()
        sizes = self.study_sizes
        if sizes.M + max(sizes.m_values) > self.horizon:
            raise ValueError(
                f"model {self.name!r}: sizes.M + max(sizes.m_values) must be <= horizon = {self.horizon}, "
                f"got {sizes.M} + {max(sizes.m_values)}"
            )

    def _check_names_and_grid(self) -> None:
        for field_name in ("state_names", "input_names", "output_names", "param_names"):
            names = getattr(self, field_name)
            if isinstance(names, str) or len(names) < 1:
                raise ValueError(f"model {self.name!r}: {field_name} must be a non-empty tuple of names, got {names!r}")
        if not isinstance(self.horizon, int) or isinstance(self.horizon, bool) or self.horizon < 1:
            raise ValueError(f"model {self.name!r}: horizon must be an integer >= 1, got {self.horizon!r}")
        if not isinstance(self.dt, (int, float)) or not math.isfinite(self.dt) or self.dt <= 0:
            raise ValueError(f"model {self.name!r}: dt must be positive and finite, got {self.dt!r}")

    def _check_vectors(self) -> None:
        """Bounds and parameter vectors: one entry per name, finite (state bounds may be
        infinite), each lower bound at most its upper one."""
        checks = {
            "input_lower": (self.input_lower, self.n_u),
            "input_upper": (self.input_upper, self.n_u),
            "x0_lower": (self.x0_lower, self.n_x),
            "x0_upper": (self.x0_upper, self.n_x),
            "w_nominal": (self.w_nominal, self.n_w),
            "w_sigma": (self.w_sigma, self.n_w),
        }
        if self.state_lower is not None:
            checks["state_lower"] = (self.state_lower, self.n_x)
        if self.state_upper is not None:
            checks["state_upper"] = (self.state_upper, self.n_x)
        for field_name, (values, expected) in checks.items():
            if len(values) != expected:
                raise ValueError(f"model {self.name!r}: {field_name} has {len(values)} entries, expected {expected}")
            if not np.all(np.isfinite(values)) and not field_name.startswith("state_"):
                raise ValueError(f"model {self.name!r}: {field_name} must be finite, got {tuple(values)}")
        for lower, upper in (("input_lower", "input_upper"), ("x0_lower", "x0_upper"), ("state_lower", "state_upper")):
            lo, hi = getattr(self, lower), getattr(self, upper)
            if lo is None or hi is None:
                continue
            wrong = np.flatnonzero(np.asarray(lo, dtype=float) > np.asarray(hi, dtype=float))
            if wrong.size:
                i = int(wrong[0])
                raise ValueError(
                    f"model {self.name!r}: {lower} must not exceed {upper}, got {lo[i]} > {hi[i]} at entry {i}"
                )

    def _check_parameters(self) -> None:
        if np.any(np.asarray(self.w_nominal, dtype=float) <= 0):
            raise ValueError(
                f"model {self.name!r}: w_nominal must be > 0 (w = (1 + nu) w0 is drawn until positive), "
                f"got {self.w_nominal}"
            )
        if np.any(np.asarray(self.w_sigma, dtype=float) < 0):
            raise ValueError(f"model {self.name!r}: w_sigma must be >= 0, got {self.w_sigma}")
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"model {self.name!r}: substeps must be an integer >= 1, got {self.substeps!r}")

    def _check_presentation(self) -> None:
        """Display names and units name only what the model has; one class name per class."""
        known = {*self.state_names, *self.input_names, *self.output_names, *self.param_names, "time", "cost"}
        for field_name in ("display_names", "units"):
            unknown = sorted(set(getattr(self, field_name)) - known)
            if unknown:
                raise ValueError(
                    f"model {self.name!r}: {field_name} names {unknown}, which are not among its states, inputs, "
                    f"outputs, parameters, 'time' or 'cost'"
                )
        if self.class_names is not None:
            expected = len(self.input_bins.classes) if self.input_bins is not None else 0
            if len(self.class_names) != expected:
                raise ValueError(
                    f"model {self.name!r}: class_names has {len(self.class_names)} entries, expected {expected} "
                    "(one per class of input_bins)"
                )

    def _check_expressions(self) -> None:
        """f, h and l have the declared sizes, are finite at the centre of X0 (under the
        middle input and w0), and the output depends on the state (else nothing to learn)."""
        x, u, w = ca.SX.sym("x", self.n_x), ca.SX.sym("u", self.n_u), ca.SX.sym("w", self.n_w)
        expressions = {}
        for field_name, expression, size, expected in (
            ("dynamics", self.dynamics, self.n_x, f"{self.n_x}, one per state name"),
            ("output", self.output, self.n_y, f"{self.n_y}, one per output name"),
            ("stage_cost", self.stage_cost, 1, "1 (a scalar)"),
        ):
            try:
                value = ca.SX(expression(x, u, w))
            except Exception as error:  # a user's plant: any failure is a wrong f, h or l
                raise ValueError(
                    f"model {self.name!r}: {field_name}(x, u, w) fails on symbols of sizes "
                    f"n_x={self.n_x}, n_u={self.n_u}, n_w={self.n_w} ({type(error).__name__}: {error})"
                ) from None
            if value.numel() != size:
                raise ValueError(
                    f"model {self.name!r}: {field_name}() returns {value.numel()} values, expected {expected}"
                )
            expressions[field_name] = ca.vec(value)
        if not ca.depends_on(expressions["output"], x):
            raise ValueError(
                f"model {self.name!r}: output does not depend on the state, so a window of outputs holds "
                "nothing to learn a feedback from"
            )
        centre = 0.5 * (np.asarray(self.x0_lower, dtype=float) + np.asarray(self.x0_upper, dtype=float))
        middle = 0.5 * (np.asarray(self.input_lower, dtype=float) + np.asarray(self.input_upper, dtype=float))
        nominal = np.asarray(self.w_nominal, dtype=float)
        for field_name, value in expressions.items():
            numeric = np.asarray(ca.Function("check", [x, u, w], [value])(centre, middle, nominal), dtype=float)
            if not np.all(np.isfinite(numeric)):
                raise ValueError(
                    f"model {self.name!r}: {field_name} is not finite at the centre of X0 "
                    f"(x = {centre.tolist()}, u = {middle.tolist()}, w = w_nominal): {numeric.ravel().tolist()}"
                )

    def _check_bins(self) -> None:
        bins = self.input_bins
        if bins is None:
            return
        if not isinstance(bins, (InputBins, PerInputBins)):
            raise ValueError(f"model {self.name!r}: input_bins must be InputBins, PerInputBins or None")
        if bins.n_inputs != self.n_u:
            raise ValueError(
                f"model {self.name!r}: input_bins classify {bins.n_inputs} input(s), but {self.n_u} inputs are declared"
                + ("; use PerInputBins with one InputBins per input" if isinstance(bins, InputBins) else "")
            )

    @property
    def study_sizes(self) -> PlantSizes:
        """The trade-off study's sizes: the declared ones, or the paper's scenario counts
        with M = min(10, N // 10) and five m up to N - M."""
        if self.sizes is not None:
            return self.sizes
        M = min(10, self.horizon // 10)
        room = self.horizon - M
        m_values = tuple(sorted({max(1, round(room * f)) for f in (0.2, 0.4, 0.6, 0.8, 1.0)}))
        return PlantSizes(M=M, m_values=m_values)

    @property
    def learner(self) -> str:
        """The default learner: the paper's forest classifier where the model declares
        input classes (a bang-bang optimum), the forest regressor where it does not."""
        return "rf_classifier" if self.input_bins is not None else "rf_regressor"

    @property
    def n_x(self) -> int:
        return len(self.state_names)

    @property
    def n_u(self) -> int:
        return len(self.input_names)

    @property
    def n_y(self) -> int:
        return len(self.output_names)

    @property
    def n_w(self) -> int:
        return len(self.param_names)

    def display(self, name: str) -> str:
        """``name`` as a reader knows it: "product concentration x2" (the display name,
        with the symbol when they differ)."""
        shown = self.display_names.get(name, name)
        return shown if shown == name or name in ("time", "cost") else f"{shown} {name}"

    def axis_label(self, name: str) -> str:
        """The display name and the unit in brackets, when the model declares one."""
        unit = self.units.get(name)
        return f"{self.display(name)} [{unit}]" if unit else self.display(name)

    def class_label(self, label: int) -> str:
        """Class ``label`` (1-based) as "u_max (0.449)": its name and the input it applies."""
        if self.input_bins is None:
            return str(label)
        index = int(label) - 1
        applied = self.input_bins.inputs(np.array([label]))[0]  # one value per input
        value = applied[0]
        if self.class_names:
            name = self.class_names[index]
        elif self.n_u == 1 and value == self.input_lower[0]:
            name = "u_min"
        elif self.n_u == 1 and value == self.input_upper[0]:
            name = "u_max"
        else:
            name = f"class {int(label)}"
        return f"{name} ({', '.join(f'{v:g}' for v in applied)})"

    @property
    def lower_state_bounds(self) -> np.ndarray:
        if self.state_lower is None:
            return np.full(self.n_x, -np.inf)
        return np.asarray(self.state_lower, dtype=float)

    @property
    def upper_state_bounds(self) -> np.ndarray:
        if self.state_upper is None:
            return np.full(self.n_x, np.inf)
        return np.asarray(self.state_upper, dtype=float)


_REGISTRY: dict[str, PlantModel] = {}
_BUILTINS_LOADED = False


def register_model(model: PlantModel) -> PlantModel:
    """Make ``model`` available by name; registering a different model twice is an error."""
    existing = _REGISTRY.get(model.name)
    if existing is not None and existing is not model:
        raise ValueError(f"a model named {model.name!r} is already registered")
    _REGISTRY[model.name] = model
    return model


def _load_builtin_models() -> None:
    global _BUILTINS_LOADED
    if _BUILTINS_LOADED:
        return
    from plants import models as package

    for module in pkgutil.iter_modules(package.__path__):
        importlib.import_module(f"{package.__name__}.{module.name}")
    _BUILTINS_LOADED = True


def available_models() -> list[str]:
    _load_builtin_models()
    return sorted(_REGISTRY)


#: Environment variable: comma-separated ``module:attr`` model names that may be imported
#: (the allow-list).  :func:`trust_model` adds to it, so worker processes started
#: afterwards (a Dask LocalCluster) may import what the user named here.
TRUSTED_MODELS_ENV = "MPC_FACTORY_TRUSTED_MODELS"

#: Environment variable: directories (os.pathsep-separated) that trusted ``module:attr``
#: plants were imported from here; a worker process started since (whose ``sys.path``
#: was fixed before the user's module was found) looks there too.
MODEL_PATHS_ENV = "MPC_FACTORY_MODEL_PATHS"

#: This package: a ValueError raised in its own code while a user's module is imported
#: is a plant refusing itself (PlantModel's checks), anything else the module's own error.
_PACKAGE_DIR = Path(__file__).resolve().parent

#: What a ``model`` field or ``--model`` flag takes, said once for every config and command.
MODEL_HELP = "Plant: a registered name (mpc-factory models) or your own module:attr (imported because you name it)."

_TRUSTED: set[str] = set()
_IMPORTED: dict[str, PlantModel] = {}
_SOURCES: dict[str, str] = {}  # a plant's name -> the module:attr it was first imported as


class ModelNotAvailable(ValueError):
    """The named model is not registered, or is ``module:attr`` code nobody trusted."""


class ModelImportFailed(ModelNotAvailable):
    """A trusted ``module:attr`` model's module could not be imported, or raised, here."""


def trusted_models() -> set[str]:
    """``module:attr`` names that may be imported: those trusted here and the allow-list."""
    allowed = os.environ.get(TRUSTED_MODELS_ENV, "")
    return _TRUSTED | {name.strip() for name in allowed.split(",") if name.strip()}


def trust_model(name: str) -> None:
    """Allow importing ``name`` (``module:attr``): the user named it in a config or a flag.

    Never call this with a name read from a store: a store is data, and whoever wrote it
    must not choose code that runs when it is opened.
    """
    if ":" not in name or name in trusted_models():
        return
    _TRUSTED.add(name)
    allowed = [item for item in os.environ.get(TRUSTED_MODELS_ENV, "").split(",") if item.strip()]
    os.environ[TRUSTED_MODELS_ENV] = ",".join([*allowed, name])


def _remember_import_root(module, module_name: str) -> None:
    """Note the ``sys.path`` entry ``module`` was found under, for later worker processes."""
    path = getattr(module, "__file__", None)
    if not path:
        return
    depth = module_name.count(".") + (Path(path).name == "__init__.py")
    root = str(Path(path).resolve().parents[depth])
    known = [item for item in os.environ.get(MODEL_PATHS_ENV, "").split(os.pathsep) if item]
    if root not in known:
        os.environ[MODEL_PATHS_ENV] = os.pathsep.join([*known, root])


def _refused_by_plant_checks(error: BaseException) -> bool:
    """Whether ``error`` was raised by this package's own checks of a plant (a
    PlantModel, its sizes or its bins refusing themselves), not by the user's code."""
    frame = error.__traceback__
    while frame is not None and frame.tb_next is not None:
        frame = frame.tb_next
    return frame is not None and Path(frame.tb_frame.f_code.co_filename).resolve().parent == _PACKAGE_DIR


def _import_failure(name: str, module_name: str, error: Exception) -> str:
    """One line naming the module and what its import raised (a CasADi message has newlines)."""
    message = " ".join(str(error).split())
    if isinstance(error, ValueError) and _refused_by_plant_checks(error):
        return f"model: {name!r} is refused: {message}"
    if isinstance(error, ImportError | AttributeError):
        return f"model: cannot load {name!r} ({type(error).__name__}: {message})"
    return f"model: importing module {module_name!r} (for {name!r}) raised {type(error).__name__}: {message}"


def is_registered(name: str) -> bool:
    """Whether ``name`` resolves without importing anything new."""
    _load_builtin_models()
    return name in _REGISTRY or name in _IMPORTED


def get_model(name: str) -> PlantModel:
    """The registered model called ``name``, or a trusted user model ``module:attr``.

    ``module:attr`` is imported only when it was named by the user (:func:`trust_model`,
    which a config naming it calls) or is on the ``MPC_FACTORY_TRUSTED_MODELS``
    allow-list; a store naming it is not enough.
    """
    _load_builtin_models()
    if name in _REGISTRY:
        return _REGISTRY[name]
    if name in _IMPORTED:
        return _IMPORTED[name]
    if ":" in name:
        if name not in trusted_models():
            raise ModelNotAvailable(
                f"model: {name!r} is code to import (module:attr) that was not named by you; "
                "it is imported only when you name it (--model, a config's model field) or "
                f"list it in {TRUSTED_MODELS_ENV}. Reading the store's data works without it."
            )
        module_name, _, attr = name.partition(":")
        for directory in os.environ.get(MODEL_PATHS_ENV, "").split(os.pathsep):
            if directory and directory not in sys.path:
                sys.path.append(directory)
        try:
            module = importlib.import_module(module_name)
            _remember_import_root(module, module_name)
            model = getattr(module, attr)
        except Exception as error:  # a user's module may raise anything at import
            raise ModelImportFailed(_import_failure(name, module_name, error)) from None
        if not isinstance(model, PlantModel):
            raise ModelNotAvailable(f"model: {name!r} is a {type(model).__name__}, not a PlantModel")
        already_registered = _REGISTRY.get(model.name) is model  # a module re-exporting a built-in plant
        _IMPORTED[name] = register_model(model)
        if not already_registered:
            _SOURCES.setdefault(model.name, name)
        return model
    raise ModelNotAvailable(f"model: unknown model {name!r}; registered models are {available_models()}")


def module_source(model_name: str) -> str | None:
    """The ``module:attr`` the plant called ``model_name`` was imported as here, or None
    (a registered plant, or one this process has not imported)."""
    return _SOURCES.get(model_name)


def module_file_sha256(source: str) -> str:
    """SHA-256 of the file that defines ``module:attr`` (found, not executed: only its
    parent packages, if any, are imported to locate it)."""
    module_name = source.partition(":")[0]
    module = sys.modules.get(module_name)
    path = getattr(module, "__file__", None)
    if path is None:
        for directory in os.environ.get(MODEL_PATHS_ENV, "").split(os.pathsep):
            if directory and directory not in sys.path:
                sys.path.append(directory)
        try:
            spec = importlib.util.find_spec(module_name)
        except (ImportError, ValueError) as error:
            raise ModelNotAvailable(f"model_source: cannot find {source!r} ({type(error).__name__})") from None
        path = spec.origin if spec is not None else None
        if path is None or not Path(path).is_file():
            raise ModelNotAvailable(f"model_source: cannot find the file of {source!r} on sys.path")
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
