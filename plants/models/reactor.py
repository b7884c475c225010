"""The parallel reactor of Mueller et al. (2014), exactly as in the paper's section IV.

    x1' = 1 - w1 x1^2 e^(-1/x3) - w2 x1 e^(-w3/x3) - x1
    x2' = w1 x1^2 e^(-1/x3) - x2
    x3' = u - x3
    y = x2,   u in [0.049, 0.449],   J = -sum_{i=1..N} x2_i

The plant is stiff near x3 = u_max (fastest eigenvalue * dt about -2.7 at nominal w,
past RK4's stability edge for large w2 or small w3), so each 0.02 s period is
integrated with 12 RK4 substeps; ``tests/plants/test_discretization.py`` proves the
scheme against scipy's Radau on the whole sampled parameter distribution.
"""

import casadi as ca

from plants.labels import PAPER_BINS
from plants.model import PlantModel, PlantSizes, register_model


def _dynamics(x, u, w):
    x1, x2, x3 = x[0], x[1], x[2]
    r1 = w[0] * x1**2 * ca.exp(-1.0 / x3)
    r2 = w[1] * x1 * ca.exp(-w[2] / x3)
    return ca.vertcat(1.0 - r1 - r2 - x1, r1 - x2, u[0] - x3)


def _output(x, u, w):
    return x[1]


def _stage_cost(x_next, u, w):
    return -x_next[1]


PARALLEL_REACTOR = register_model(
    PlantModel(
        name="parallel_reactor",
        description="Parallel reactor (Mueller et al. 2014) of Alamir's paper, section IV",
        state_names=("x1", "x2", "x3"),
        input_names=("u",),
        output_names=("x2",),
        param_names=("w1", "w2", "w3"),
        dynamics=_dynamics,
        output=_output,
        stage_cost=_stage_cost,
        input_lower=(0.049,),
        input_upper=(0.449,),
        x0_lower=(1e-4, 1e-4, 1e-4),
        x0_upper=(0.5, 0.2, 0.25),
        w_nominal=(1e4, 400.0, 0.55),
        w_sigma=(0.33, 0.33, 0.33),
        dt=0.02,
        horizon=250,
        # Concentrations stay non-negative and the temperature positive (e^(-1/x3)
        # explodes for x3 < 0): these keep IPOPT's iterates physical.
        state_lower=(0.0, 0.0, 1e-5),
        state_upper=(2.0, 2.0, 2.0),
        substeps=12,
        input_bins=PAPER_BINS,
        # Section IV: x1, x2 the reactant's and the product's concentrations, x3 the
        # mixture's temperature, u the heat flow; the model is scaled (no physical units),
        # time in the paper's "time units" (a sampling period of 0.02 of them).
        display_names={
            "x1": "reactant concentration",
            "x2": "product concentration",
            "x3": "temperature",
            "u": "heat flow",
            "w1": "rate constant of the product reaction",
            "w2": "rate constant of the side reaction",
            "w3": "activation temperature of the side reaction",
            "time": "time",
            "cost": "cost J = -sum of x2",
        },
        units={name: "-" for name in ("x1", "x2", "x3", "u", "w1", "w2", "w3", "cost")} | {"time": "time units"},
        class_names=("u_min", "interior", "u_max"),
        # The paper's: n_q 500 and n_v 100, M = 10, m in {10, 50, 100, 150, 200}.
        sizes=PlantSizes(),
    )
)
