"""Plant models as data: names, CasADi dynamics, cost, bounds and the scenario distribution.

A model is a frozen description; nothing here builds a solver.  Adding a plant means
writing one module under ``control/models/`` (or any importable module) that calls
:func:`register_model` on a :class:`PlantModel`; the registry finds it by name.
"""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np

from control.labels import InputBins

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
                raise ValueError(
                    f"model {self.name!r}: {field_name} has {len(values)} entries, "
                    f"expected {expected}"
                )
        if np.any(np.asarray(self.input_lower) > np.asarray(self.input_upper)):
            raise ValueError(f"model {self.name!r}: input_lower must not exceed input_upper")
        if np.any(np.asarray(self.x0_lower) > np.asarray(self.x0_upper)):
            raise ValueError(f"model {self.name!r}: x0_lower must not exceed x0_upper")
        if self.substeps < 1:
            raise ValueError(f"model {self.name!r}: substeps must be >= 1")
        y = self.output(
            ca.SX.sym("x", self.n_x), ca.SX.sym("u", self.n_u), ca.SX.sym("w", self.n_w)
        )
        if y.numel() != self.n_y:
            raise ValueError(
                f"model {self.name!r}: output() returns {y.numel()} values, "
                f"but {self.n_y} output names are declared"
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
    from control import models as package

    for module in pkgutil.iter_modules(package.__path__):
        importlib.import_module(f"{package.__name__}.{module.name}")
    _BUILTINS_LOADED = True


def available_models() -> list[str]:
    _load_builtin_models()
    return sorted(_REGISTRY)


def get_model(name: str) -> PlantModel:
    """The registered model called ``name``; ``module:attr`` imports a user's model first."""
    _load_builtin_models()
    if name not in _REGISTRY and ":" in name:
        module_name, _, attr = name.partition(":")
        model = getattr(importlib.import_module(module_name), attr)
        if not isinstance(model, PlantModel):
            raise ValueError(f"model: {name!r} is a {type(model).__name__}, not a PlantModel")
        return register_model(model)
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"model: unknown model {name!r}; registered models are {available_models()}"
        ) from None
