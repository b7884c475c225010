"""The CSTR of Klatt and Engell (1998) with two inputs, as in do-mpc's CSTR example.

A van de Vusse reaction A -> B -> C, 2A -> D in a cooled tank:

    C_a' = F (C_A0 - C_a) - K1 C_a - K3 C_a^2
    C_b' = -F C_b + K1 C_a - K2 C_b
    T_R' = (K1 C_a H_ab + K2 C_b H_bc + K3 C_a^2 H_ad) / (-rho Cp) + F (T_in - T_R)
           + K_w A_R (T_K - T_R) / (rho Cp V_R)
    T_K' = (1000 Q + K_w A_R (T_R - T_K)) / (m_k Cp_k)
    K1 = beta K0_ab e^(-E_ab / (T_R + 273.15)),  K2 = K0_bc e^(-E_bc / (T_R + 273.15)),
    K3 = K0_ad e^(-alpha E_ad / (T_R + 273.15))

Every constant is do-mpc's ``examples/CSTR/template_model.py`` (time in hours,
temperatures in degrees C); its bounds are ``template_mpc.py``'s: F in [5, 100] 1/h,
Q in [-8.5, 0] MJ/h (do-mpc's Q_dot in kJ/h divided by 1000, so that both inputs are
of order 1 to 100 in the NLP), dt = 0.005 h.  The uncertain parameters are do-mpc's:
alpha (activation energy of the side reaction) and beta (rate of the main one), whose
robust MPC uses alpha in {0.95, 1, 1.05} and beta in {0.9, 1, 1.1}; here those are the
+-1 sigma points of the sampled normal (sigma 5 % and 10 %).

Only the two temperatures are measured; the controller must infer the concentrations
and (alpha, beta) from their window.  The stage cost is do-mpc's tracking of
C_b = 0.6 mol/l plus a small effort term standing in for its penalty on input moves
(the stage cost sees the input of the interval only).  The optimal inputs are not
bang-bang, so the model declares no input classes: its learners are regressors.

The initial states are a box around do-mpc's x0 = (0.8, 0.5, 134.14, 130.0).  The
plant is mildly stiff at dt = 0.005 h (the jacket's rate alone is about 90 1/h, 0.45
per period, and the reaction rates grow fast with T_R); against scipy's Radau on the
sampled distribution under random inputs (``tests/plants/test_discretization.py``) the
worst relative state error is 3.4e-4 with 4 RK4 substeps, 5.9e-5 with 6 and 1.7e-5
with the 8 used here.
"""

import casadi as ca

from plants.model import PlantModel, PlantSizes, register_model

K0_AB, K0_BC, K0_AD = 1.287e12, 1.287e12, 9.043e9  # 1/h, 1/h, l/(mol h)
E_AB, E_BC, E_AD = 9758.3, 9758.3, 8560.0  # activation energies over R [K]
H_AB, H_BC, H_AD = 4.2, -11.0, -41.85  # reaction enthalpies [kJ/mol]
RHO, CP, CP_K = 0.9342, 3.01, 2.0  # kg/l, kJ/(kg K), kJ/(kg K)
A_R, V_R, M_K = 0.215, 10.01, 5.0  # m^2, l, kg
T_IN, K_W = 130.0, 4032.0  # degrees C, kJ/(h m^2 K)
C_A0 = (5.7 + 4.5) / 2.0  # mol/l
C_B_SETPOINT = 0.6
DT = 0.005


def _dynamics(x, u, w):
    c_a, c_b, t_r, t_k = x[0], x[1], x[2], x[3]
    feed, heat = u[0], 1000.0 * u[1]  # heat in kJ/h
    alpha, beta = w[0], w[1]
    kelvin = t_r + 273.15
    k1 = beta * K0_AB * ca.exp(-E_AB / kelvin)
    k2 = K0_BC * ca.exp(-E_BC / kelvin)
    k3 = K0_AD * ca.exp(-alpha * E_AD / kelvin)
    return ca.vertcat(
        feed * (C_A0 - c_a) - k1 * c_a - k3 * c_a**2,
        -feed * c_b + k1 * c_a - k2 * c_b,
        (k1 * c_a * H_AB + k2 * c_b * H_BC + k3 * c_a**2 * H_AD) / (-RHO * CP)
        + feed * (T_IN - t_r)
        + K_W * A_R * (t_k - t_r) / (RHO * CP * V_R),
        (heat + K_W * A_R * (t_r - t_k)) / (M_K * CP_K),
    )


def _output(x, u, w):
    return ca.vertcat(x[2], x[3])


def _stage_cost(x_next, u, w):
    # do-mpc's lterm (C_b - 0.6)^2, and 1e-3 of each input's squared share of its range.
    return (x_next[1] - C_B_SETPOINT) ** 2 + 1e-3 * ((u[0] / 100.0) ** 2 + (u[1] / 8.5) ** 2)


CSTR = register_model(
    PlantModel(
        name="cstr",
        description="CSTR of Klatt and Engell (do-mpc's example): inputs feed F and cooling Q, temperatures measured",
        state_names=("C_a", "C_b", "T_R", "T_K"),
        input_names=("F", "Q"),
        output_names=("T_R", "T_K"),
        param_names=("alpha", "beta"),
        dynamics=_dynamics,
        output=_output,
        stage_cost=_stage_cost,
        input_lower=(5.0, -8.5),
        input_upper=(100.0, 0.0),
        x0_lower=(0.5, 0.3, 125.0, 120.0),
        x0_upper=(1.1, 0.7, 140.0, 135.0),
        w_nominal=(1.0, 1.0),
        w_sigma=(0.05, 0.1),
        dt=DT,
        horizon=50,
        # do-mpc's state bounds, with T_R's soft 140 degrees C as a hard 150.
        state_lower=(0.1, 0.1, 50.0, 50.0),
        state_upper=(2.0, 2.0, 150.0, 140.0),
        substeps=8,
        input_bins=None,
        sizes=PlantSizes(quick_n_q=100, quick_n_v=40, paper_n_q=300, paper_n_v=100, M=5, m_values=(5, 15, 25, 35, 45)),
    )
)
