"""What a user would pick instead: the same OCP written with do-mpc, side by side.

    pip install do-mpc            # optional dependency: the project's extra "compare"
    python benchmarks/dompc_compare.py --n-scenarios 24 --seed 0

do-mpc 5 with its defaults (orthogonal collocation on finite elements, IPOPT, do-mpc's
own initial guess), the paper's reactor and cost (``lterm = mterm = -x2``: the same
argmin as -sum_{i=1..N} x2_i), horizon N = 250, dt = 0.02; w enters as a time-varying
parameter set per scenario, so one do-mpc setup serves every scenario.  The factory's
solver (as ``solve_chunk`` builds it) runs on the same paper-distributed scenarios,
interleaved.  Both optimal input sequences are re-simulated with scipy's Radau, so
costs are compared on the continuous plant.  The last line is the total-time ratio.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from solve_speed import continuous_costs

from optimal_control.campaign import CampaignSpec
from plants.sampling import draw_scenarios
from tasks.solving import _solver_for


class DoMpcOcp:
    def __init__(self, model, horizon: int):
        import do_mpc

        plant = do_mpc.model.Model("continuous")
        x = [plant.set_variable("_x", name) for name in model.state_names]
        u = plant.set_variable("_u", "u")
        w = [plant.set_variable("_tvp", name) for name in model.param_names]
        import casadi as ca

        rhs = model.dynamics(ca.vertcat(*x), ca.vertcat(u), ca.vertcat(*w))
        for k, name in enumerate(model.state_names):
            plant.set_rhs(name, rhs[k])
        plant.setup()
        mpc = do_mpc.controller.MPC(plant)
        mpc.settings.n_horizon = horizon
        mpc.settings.t_step = model.dt
        mpc.settings.store_full_solution = True
        mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
        mpc.set_objective(lterm=-x[1], mterm=-x[1])
        mpc.set_rterm(u=0.0)
        mpc.bounds["lower", "_u", "u"] = model.input_lower[0]
        mpc.bounds["upper", "_u", "u"] = model.input_upper[0]
        for k, name in enumerate(model.state_names):
            mpc.bounds["lower", "_x", name] = model.lower_state_bounds[k]
            mpc.bounds["upper", "_x", name] = model.upper_state_bounds[k]
        template = mpc.get_tvp_template()
        self._w = np.asarray(model.w_nominal, dtype=float)

        def tvp(_t):
            for k in range(horizon + 1):
                for j, name in enumerate(model.param_names):
                    template["_tvp", k, name] = self._w[j]
            return template

        mpc.set_tvp_fun(tvp)
        mpc.setup()
        self.mpc, self.horizon = mpc, horizon

    def solve(self, x0, w):
        self._w = np.asarray(w, dtype=float)
        self.mpc.reset_history()
        self.mpc.x0 = x0
        self.mpc.set_initial_guess()
        started = time.perf_counter()
        self.mpc.make_step(np.asarray(x0, dtype=float).reshape(-1, 1))
        seconds = time.perf_counter() - started
        stats = self.mpc.solver_stats
        u = np.array([float(self.mpc.opt_x_num["_u", k, 0]) for k in range(self.horizon)])[:, None]
        return seconds, bool(stats["success"]), int(stats["iter_count"]), u


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-scenarios", type=int, default=24)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--smoke", action="store_true", help="2 scenarios, horizon 30")
    args = parser.parse_args()
    horizon = 30 if args.smoke else None
    n = 2 if args.smoke else args.n_scenarios

    spec = CampaignSpec(model="parallel_reactor", n_scenarios=n, seed=args.seed, horizon=horizon).resolved()
    model = spec.plant
    factory = _solver_for(spec.to_json())
    factory.prepare()
    dompc = DoMpcOcp(model, spec.horizon)
    draws = draw_scenarios(model, spec.seed, range(n))
    rows = []
    for i, (x0, w) in enumerate(zip(draws.x0, draws.w, strict=True)):
        t_d, ok_d, it_d, u_d = dompc.solve(x0, w)
        s = factory.solve(x0, w)
        u_d = np.clip(u_d, model.input_lower, model.input_upper)
        j_d, j_f = continuous_costs(model, x0, w, [u_d, s.u])
        rows.append((t_d, ok_d, it_d, s.solve_time, s.succeeded, s.iterations, j_d, j_f))
        print(
            f"scenario {i:3d}  do-mpc {t_d:7.3f} s {it_d:4d} it {'ok ' if ok_d else 'FAIL'}  "
            f"factory {s.solve_time:6.3f} s {s.iterations:4d} it  J {j_d:10.5f} / {j_f:10.5f}",
            flush=True,
        )
    t_d, ok_d, _, t_f, ok_f, _, j_d, j_f = (np.array(c) for c in zip(*rows, strict=True))
    both = ok_d.astype(bool) & ok_f.astype(bool)
    rel = (j_f[both] - j_d[both]) / np.abs(j_d[both])
    print(f"do-mpc : median {np.median(t_d):.3f} s, total {t_d.sum():.1f} s, converged {int(ok_d.sum())}/{n}")
    print(f"factory: median {np.median(t_f):.3f} s, total {t_f.sum():.1f} s, converged {int(ok_f.sum())}/{n}")
    print(
        f"where both converged ({both.sum()}): factory better by > 1e-4 rel in "
        f"{np.sum(rel < -1e-4)}, worse in {np.sum(rel > 1e-4)}, mean J {j_d[both].mean():.4f} "
        f"(do-mpc) vs {j_f[both].mean():.4f}"
    )
    print(f"total-time ratio (do-mpc / factory): {t_d.sum() / t_f.sum():.2f}x")


if __name__ == "__main__":
    main()
