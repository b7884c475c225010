"""Plant models as data: names, CasADi dynamics, cost, bounds and the scenario distribution.

A model is a frozen description; nothing here builds a solver.  Adding a plant means
writing one module under ``plants/models/`` (or any importable module) that calls
:func:`register_model` on a :class:`PlantModel`; the registry finds it by name.
"""

from __future__ import annotations

import importlib
import os
import pkgutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from plants.labels import InputBins

# f(x, u, w) -> dx/dt ;  h(x, u, w) -> y ;  l(x_next, u, w) -> stage cost of one interval
Expression = Callable[[ca.SX, ca.SX, ca.SX], ca.SX]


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
    # Classes of the input for classifiers (paper eq. 18); None: regression only.
    input_bins: InputBins | None = None
    # How a reader sees the model: a display name and a unit per name of a state, input,
    # output or parameter, and for "time" and "cost" (the closed-loop cost J). A name
    # left out is shown as itself, without a unit.
    display_names: Mapping[str, str] = field(default_factory=dict)
    units: Mapping[str, str] = field(default_factory=dict)
    # Names of the input classes (input_bins' order), e.g. ("u_min", "interior", "u_max").
    class_names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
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
        if np.any(np.asarray(self.input_lower) > np.asarray(self.input_upper)):
            raise ValueError(f"model {self.name!r}: input_lower must not exceed input_upper")
        if np.any(np.asarray(self.x0_lower) > np.asarray(self.x0_upper)):
            raise ValueError(f"model {self.name!r}: x0_lower must not exceed x0_upper")
        if self.substeps < 1:
            raise ValueError(f"model {self.name!r}: substeps must be >= 1")
        known = {*self.state_names, *self.input_names, *self.output_names, *self.param_names, "time", "cost"}
        for field_name in ("display_names", "units"):
            unknown = sorted(set(getattr(self, field_name)) - known)
            if unknown:
                raise ValueError(
                    f"model {self.name!r}: {field_name} names {unknown}, which are not among its states, inputs, "
                    f"outputs, parameters, 'time' or 'cost'"
                )
        if self.class_names is not None:
            expected = len(self.input_bins.values) if self.input_bins is not None else 0
            if len(self.class_names) != expected:
                raise ValueError(
                    f"model {self.name!r}: class_names has {len(self.class_names)} entries, expected {expected} "
                    "(one per class of input_bins)"
                )
        y = self.output(ca.SX.sym("x", self.n_x), ca.SX.sym("u", self.n_u), ca.SX.sym("w", self.n_w))
        if y.numel() != self.n_y:
            raise ValueError(
                f"model {self.name!r}: output() returns {y.numel()} values, but {self.n_y} output names are declared"
            )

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
        value = self.input_bins.values[index]
        if self.class_names:
            name = self.class_names[index]
        elif self.n_u == 1 and value == self.input_lower[0]:
            name = "u_min"
        elif self.n_u == 1 and value == self.input_upper[0]:
            name = "u_max"
        else:
            name = f"class {int(label)}"
        return f"{name} ({value:g})"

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

_TRUSTED: set[str] = set()
_IMPORTED: dict[str, PlantModel] = {}


class ModelNotAvailable(ValueError):
    """The named model is not registered, or is ``module:attr`` code nobody trusted."""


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
        try:
            model = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as error:
            raise ModelNotAvailable(f"model: cannot load {name!r} ({type(error).__name__}: {error})") from None
        if not isinstance(model, PlantModel):
            raise ModelNotAvailable(f"model: {name!r} is a {type(model).__name__}, not a PlantModel")
        _IMPORTED[name] = register_model(model)
        return model
    raise ModelNotAvailable(f"model: unknown model {name!r}; registered models are {available_models()}")
