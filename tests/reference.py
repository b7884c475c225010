"""Independent re-implementations of the plants for checks: plain numpy + scipy Radau.

Nothing here uses CasADi or the project's discretization, so agreement with it is
evidence, not an identity.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp
from scipy.sparse import block_diag, csr_matrix


def reactor_rhs(x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Batched reactor dynamics; x (B, 3), u (B,), w (B, 3)."""
    x1, x2, x3 = x[:, 0], x[:, 1], x[:, 2]
    r1 = w[:, 0] * x1**2 * np.exp(-1.0 / x3)
    r2 = w[:, 1] * x1 * np.exp(-w[:, 2] / x3)
    return np.stack([1.0 - r1 - r2 - x1, r1 - x2, u - x3], axis=1)


def reactor_jacobian(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    x1, x3 = x[:, 0], x[:, 2]
    e1, e2 = np.exp(-1.0 / x3), np.exp(-w[:, 2] / x3)
    dr1 = np.stack([2 * w[:, 0] * x1 * e1, 0 * x1, w[:, 0] * x1**2 * e1 / x3**2], axis=1)
    dr2 = np.stack([w[:, 1] * e2, 0 * x1, w[:, 1] * x1 * e2 * w[:, 2] / x3**2], axis=1)
    jac = np.zeros((x.shape[0], 3, 3))
    jac[:, 0] = -dr1 - dr2
    jac[:, 0, 0] -= 1.0
    jac[:, 1] = dr1
    jac[:, 1, 1] -= 1.0
    jac[:, 2, 2] = -1.0
    return jac


def van_der_pol_rhs(x, u, w):
    return np.stack([x[:, 1], w[:, 0] * (1 - x[:, 0] ** 2) * x[:, 1] - x[:, 0] + u], axis=1)


def cstr_rhs(x, u, w):
    """Klatt and Engell's CSTR as do-mpc writes it (kJ/h heat, degrees C); u (B, 2) = (F, Q [MJ/h])."""
    c_a, c_b, t_r, t_k = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
    feed, heat = u[:, 0], u[:, 1] * 1000.0
    alpha, beta = w[:, 0], w[:, 1]
    k1 = beta * 1.287e12 * np.exp(-9758.3 / (t_r + 273.15))
    k2 = 1.287e12 * np.exp(-9758.3 / (t_r + 273.15))
    k3 = 9.043e9 * np.exp(-alpha * 8560.0 / (t_r + 273.15))
    t_dif = t_r - t_k
    rho_cp = 0.9342 * 3.01
    return np.stack(
        [
            feed * (5.1 - c_a) - k1 * c_a - k3 * c_a**2,
            -feed * c_b + k1 * c_a - k2 * c_b,
            (k1 * c_a * 4.2 + k2 * c_b * -11.0 + k3 * c_a**2 * -41.85) / -rho_cp
            + feed * (130.0 - t_r)
            + 4032.0 * 0.215 * -t_dif / (rho_cp * 10.01),
            (heat + 4032.0 * 0.215 * t_dif) / (5.0 * 2.0),
        ],
        axis=1,
    )


def radau_trajectories(rhs, x0, u, w, dt, jacobian=None, rtol=1e-10, atol=1e-12):
    """Integrate a batch under piecewise-constant inputs, one Radau run per period.

    The batch is stacked into one system (scenarios do not interact), which keeps
    the check fast.  scipy controls the RMS of the scaled error over all components,
    so one scenario's error may be up to sqrt(B) times what it would be alone: at
    rtol 1e-10 that is still five orders below the 1e-4 the checks demand.
    x0 (B, n_x), u (B, N) or (B, N, n_u), w (B, n_w) -> x (B, N+1, n_x).
    """
    batch, n_x = x0.shape
    horizon = u.shape[1]
    x = np.empty((batch, horizon + 1, n_x))
    x[:, 0] = x0
    for k in range(horizon):
        u_k = u[:, k]

        def f(_t, z, u_k=u_k):
            return rhs(z.reshape(batch, n_x), u_k, w).reshape(-1)

        jac = None
        if jacobian is not None:

            def jac(_t, z):
                return csr_matrix(block_diag(list(jacobian(z.reshape(batch, n_x), w))))

        sol = solve_ivp(f, (0.0, dt), x[:, k].reshape(-1), method="Radau", rtol=rtol, atol=atol, jac=jac)
        if not sol.success:
            raise RuntimeError(sol.message)
        x[:, k + 1] = sol.y[:, -1].reshape(batch, n_x)
    return x
