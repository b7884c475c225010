"""Your own plant in one file: copy this module, change the physics, name it on the command line.

This example is two tanks in series, each fed by its own pump: two inputs, two
uncertain outflow coefficients, and only the lower tank's level measured.

    h1' = (q1 - k1 sqrt(h1)) / A
    h2' = (q2 + k1 sqrt(h1) - k2 sqrt(h2)) / A
    y = h2,   q1, q2 in [0, 1],   l = dt ((h2 - 1)^2 + 0.01 (q1 + q2))

Run it by ``module:attr`` (the module must be importable: put its directory on
PYTHONPATH).  A plant named this way is imported only because you named it; a store
that names it never imports it by itself::

    PYTHONPATH=examples mpc-factory generate --model my_plant:TWO_TANKS --store runs/tanks.zarr \
        --n-scenarios 40 --seed 1
    PYTHONPATH=examples mpc-factory reproduce --model my_plant:TWO_TANKS --out runs/tanks --n-q 60 --n-v 20
    PYTHONPATH=examples mpc-factory dashboard --model my_plant:TWO_TANKS --store-root runs/tanks

What to change, and what the factory checks before any solve (a wrong plant is
refused with one line naming the field):

* ``dynamics`` f(x, u, w) -> dx/dt, ``output`` h(x, u, w) -> y and ``stage_cost``
  l(x_next, u, w) -> the cost of one interval, all CasADi expressions: sizes must match
  the names (n_x, n_y, a scalar), each must be finite at the centre of X0 (middle input,
  nominal w), and y must depend on the state (else a window of outputs says nothing);
* the bounds ``input_lower``/``input_upper`` (U) and ``x0_lower``/``x0_upper`` (the box
  X0 initial states are drawn from), one entry per input or state, lower <= upper;
* ``w_nominal`` (> 0) and ``w_sigma``: w = (1 + nu) w0, nu ~ N(0, sigma) per parameter;
* ``dt`` (positive, finite) and ``horizon`` N (an integer >= 1); ``substeps``: RK4 steps per
  period (prove your choice against a stiff integrator, as tests/plants/ does for ours);
* ``state_lower``/``state_upper``: where the model is valid (the NLP stays inside);
* ``input_bins``: where the optimal inputs sit at a few values (bang-bang), one
  ``InputBins`` per input in a ``PerInputBins`` makes the learners classifiers of those
  classes; ``None`` (as where the optimum is smooth) makes them regressors;
* ``sizes``: the trade-off study's scenarios per scale, the window M and the swept m
  (each M + m <= N); without it, M and m spread over the horizon.
"""

import casadi as ca

from plants.labels import InputBins, PerInputBins  # noqa: F401  (PerInputBins: see PUMP)
from plants.model import PlantModel, PlantSizes

DT = 0.5
AREA = 1.0
SETPOINT = 1.0


def dynamics(x, u, w):
    h1, h2 = ca.fmax(x[0], 0.0), ca.fmax(x[1], 0.0)
    out1 = w[0] * ca.sqrt(h1 + 1e-6)
    return ca.vertcat((u[0] - out1) / AREA, (u[1] + out1 - w[1] * ca.sqrt(h2 + 1e-6)) / AREA)


def output(x, u, w):
    return x[1]


def stage_cost(x_next, u, w):
    return DT * ((x_next[1] - SETPOINT) ** 2 + 0.01 * (u[0] + u[1]))


# Classes of one pump (off, half, full) for a plant whose optimal inputs sit at such
# values: ``input_bins=PerInputBins((PUMP, PUMP))`` would make the learners classifiers.
# Here the optimum settles on interior flows (a quadratic tracking cost), so the plant
# declares no classes and its learners regress both flows.
PUMP = InputBins(thresholds=(0.25, 0.75), values=(0.0, 0.5, 1.0))

TWO_TANKS = PlantModel(
    name="two_tanks",
    description="Two tanks in series, a pump on each, uncertain outflows, lower level measured",
    state_names=("h1", "h2"),
    input_names=("q1", "q2"),
    output_names=("h2",),
    param_names=("k1", "k2"),
    dynamics=dynamics,
    output=output,
    stage_cost=stage_cost,
    input_lower=(0.0, 0.0),
    input_upper=(1.0, 1.0),
    x0_lower=(0.2, 0.2),
    x0_upper=(2.0, 2.0),
    w_nominal=(0.5, 0.5),
    w_sigma=(0.2, 0.2),
    dt=DT,
    horizon=20,
    state_lower=(0.0, 0.0),
    state_upper=(10.0, 10.0),
    substeps=4,
    input_bins=None,
    sizes=PlantSizes(quick_n_q=60, quick_n_v=20, paper_n_q=300, paper_n_v=100, M=3, m_values=(4, 8, 16)),
)
