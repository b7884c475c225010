"""A second, small plant: the Van der Pol oscillator with an uncertain damping.

    x1' = x2
    x2' = mu (1 - x1^2) x2 - x1 + u
    y = x1,   u in [-1, 1],   l(x, u) = dt (x1^2 + x2^2 + 0.1 u^2)

Only the position is measured and ``mu`` (nominal 1, 30 % dispersion) is unknown to
the controller, so an output feedback must infer both the velocity and the damping
from the window of past positions, the same situation as the reactor's in a few
milliseconds per solve.  It is the template for adding a plant: one file, one
``register_model`` call.
"""

import casadi as ca

from plants.labels import InputBins
from plants.model import PlantModel, register_model

_DT = 0.1


def _dynamics(x, u, w):
    return ca.vertcat(x[1], w[0] * (1.0 - x[0] ** 2) * x[1] - x[0] + u[0])


def _output(x, u, w):
    return x[0]


def _stage_cost(x_next, u, w):
    return _DT * (x_next[0] ** 2 + x_next[1] ** 2 + 0.1 * u[0] ** 2)


VAN_DER_POL = register_model(
    PlantModel(
        name="van_der_pol",
        description="Van der Pol oscillator with uncertain damping mu, position measured",
        state_names=("position", "velocity"),
        input_names=("force",),
        output_names=("position",),
        param_names=("mu",),
        dynamics=_dynamics,
        output=_output,
        stage_cost=_stage_cost,
        input_lower=(-1.0,),
        input_upper=(1.0,),
        x0_lower=(-1.5, -1.5),
        x0_upper=(1.5, 1.5),
        w_nominal=(1.0,),
        w_sigma=(0.3,),
        dt=_DT,
        horizon=40,
        substeps=4,
        # Optimal forces sit mostly at the bounds: push left, coast, push right.
        input_bins=InputBins(thresholds=(-0.5, 0.5), values=(-1.0, 0.0, 1.0)),
    )
)
