"""The factory's solver against the plain CasADi formulation a user writes first.

    python benchmarks/solve_speed.py --n-scenarios 30 --seed 0 [--multistart mid,upper]

Baseline: MX multiple shooting over the project's SX RK4 step (12 substeps), cost on
F(x_k, u_k), IPOPT defaults, not compiled, input held at mid-range with its simulated
states as the initial guess.  Candidate: the solver exactly as ``solve_chunk`` builds
it from a default campaign config (``tasks.solving``).  Both solve the same
paper-distributed scenarios, interleaved, in this one process.  Both optima are
re-simulated with scipy's Radau (rtol 1e-10), so costs are compared on the continuous
plant, not on either discretization.  The last line is the median speed ratio.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np

from optimal_control.campaign import CampaignSpec
from plants.discretization import BatchPlant, rk4_step_function
from plants.sampling import draw_scenarios
from tasks.solving import _solver_for


class PlainIpopt:
    """What a user writes first, from the CasADi examples."""

    def __init__(self, model, horizon: int, substeps: int):
        step = rk4_step_function(model, model.dt, substeps)
        n_x, n_u = model.n_x, model.n_u
        X = ca.MX.sym("X", n_x, horizon + 1)
        U = ca.MX.sym("U", n_u, horizon)
        x0 = ca.MX.sym("x0", n_x)
        w = ca.MX.sym("w", model.n_w)
        constraints, cost = [X[:, 0] - x0], 0
        for k in range(horizon):
            x_next = step(X[:, k], U[:, k], w)
            constraints.append(x_next - X[:, k + 1])
            cost += model.stage_cost(x_next, U[:, k], w)
        nlp = {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "p": ca.vertcat(x0, w), "f": cost, "g": ca.vertcat(*constraints)}
        self.solver = ca.nlpsol("plain", "ipopt", nlp, {"ipopt": {"print_level": 0, "sb": "yes"}, "print_time": False})
        self.lbx = np.concatenate([np.tile(model.lower_state_bounds, horizon + 1), np.tile(model.input_lower, horizon)])
        self.ubx = np.concatenate([np.tile(model.upper_state_bounds, horizon + 1), np.tile(model.input_upper, horizon)])
        self.model, self.horizon = model, horizon
        self.plant = BatchPlant(model, model.dt, substeps)

    def solve(self, x0, w):
        m, n = self.model, self.horizon
        u_mid = 0.5 * (np.asarray(m.input_lower) + np.asarray(m.input_upper))
        u = np.broadcast_to(u_mid, (1, n, m.n_u))
        started = time.perf_counter()
        x, _, _ = self.plant.simulate(x0[None], u, w[None])
        x = np.clip(x[0], m.lower_state_bounds, m.upper_state_bounds)
        result = self.solver(
            x0=np.concatenate([x.T.reshape(-1), u[0].T.reshape(-1)]),
            p=np.concatenate([x0, w]),
            lbx=self.lbx,
            ubx=self.ubx,
            lbg=0,
            ubg=0,
        )
        seconds = time.perf_counter() - started
        stats = self.solver.stats()
        decision = np.asarray(result["x"]).reshape(-1)
        u_opt = decision[m.n_x * (n + 1) :].reshape(n, m.n_u, order="C")
        u_opt = np.clip(u_opt, m.input_lower, m.input_upper)
        return seconds, bool(stats["success"]), int(stats["iter_count"]), u_opt


def continuous_costs(model, x0, w, inputs):
    """The paper's cost of each input sequence on the continuous plant (scipy Radau)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the independent reference
    from tests.reference import radau_trajectories, reactor_jacobian, reactor_rhs

    if model.name != "parallel_reactor":
        raise SystemExit("the scipy reference exists for the parallel reactor only")
    u = np.stack([v[:, 0] for v in inputs])
    x = radau_trajectories(
        reactor_rhs,
        np.repeat(x0[None], len(inputs), 0),
        u,
        np.repeat(w[None], len(inputs), 0),
        model.dt,
        jacobian=reactor_jacobian,
    )
    return -x[:, 1:, 1].sum(axis=1)


def _arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-scenarios", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=None)
    parser.add_argument("--multistart", default="mid", help="initial_guesses of the candidate")
    parser.add_argument("--nlp-solver", default="fatrop", choices=["fatrop", "ipopt"])
    parser.add_argument("--smoke", action="store_true", help="4 scenarios, horizon 40")
    args = parser.parse_args()
    if args.smoke:
        args.n_scenarios, args.horizon = 4, 40
    return args


def _solve_both(spec: CampaignSpec) -> list[tuple]:
    """Every scenario of ``spec`` solved by both, alternating who goes first: rows of
    (baseline seconds, solved, iterations, candidate seconds, solved, iterations, and the
    two continuous-time costs)."""
    model = spec.plant
    candidate = _solver_for(spec.to_json())
    candidate.prepare()
    baseline = PlainIpopt(model, spec.horizon, spec.substeps)
    draws = draw_scenarios(model, spec.seed, range(spec.n_scenarios))
    rows = []
    for i, (x0, w) in enumerate(zip(draws.x0, draws.w, strict=True)):
        # Alternate who goes first, so neither always gets the warmer cache.
        order = ("baseline", "candidate") if i % 2 == 0 else ("candidate", "baseline")
        result = {}
        for who in order:
            if who == "baseline":
                result[who] = baseline.solve(x0, w)
            else:
                s = candidate.solve(x0, w)
                result[who] = (s.solve_time, s.outcome == "solved", s.iterations, s.u)
        cost_b, cost_c = continuous_costs(model, x0, w, [result["baseline"][3], result["candidate"][3]])
        rows.append((*result["baseline"][:3], *result["candidate"][:3], cost_b, cost_c))
        print(
            f"scenario {i:3d}  baseline {rows[-1][0]:6.3f} s {rows[-1][2]:4d} it  "
            f"candidate {rows[-1][3]:6.3f} s {rows[-1][5]:4d} it  "
            f"J {cost_b:10.5f} / {cost_c:10.5f}",
            flush=True,
        )
    return rows


def _print_totals(spec: CampaignSpec, rows: list[tuple]) -> None:
    t_b, ok_b, it_b, t_c, ok_c, it_c, j_b, j_c = (np.array(c) for c in zip(*rows, strict=True))
    both = ok_b.astype(bool) & ok_c.astype(bool)
    relative = (j_c[both] - j_b[both]) / np.abs(j_b[both])
    print(
        f"baseline : median {np.median(t_b):.3f} s  total {t_b.sum():.1f} s  "
        f"success {ok_b.mean():.1%}  median iterations {np.median(it_b):.0f}"
    )
    print(
        f"candidate: median {np.median(t_c):.3f} s  total {t_c.sum():.1f} s  "
        f"success {ok_c.mean():.1%}  median iterations {np.median(it_c):.0f}  "
        f"({spec.nlp_solver}, starts {spec.initial_guesses})"
    )
    print(
        f"cost where both converged ({both.sum()}): equal within 1e-6 rel {np.sum(np.abs(relative) <= 1e-6)}, "
        f"candidate better {np.sum(relative < -1e-6)} (by up to {-relative.min() if len(relative) else 0:.2%}), "
        f"worse {np.sum(relative > 1e-6)} (by up to {max(relative.max(), 0) if len(relative) else 0:.2%}); "
        f"mean J {j_b[both].mean():.4f} vs {j_c[both].mean():.4f}"
    )
    print(f"total-time ratio {t_b.sum() / t_c.sum():.2f}x")
    print(f"median solve-time ratio (baseline / candidate): {np.median(t_b) / np.median(t_c):.2f}x")


def main() -> None:
    args = _arguments()
    spec = CampaignSpec(
        model="parallel_reactor",
        n_scenarios=args.n_scenarios,
        seed=args.seed,
        horizon=args.horizon,
        nlp_solver=args.nlp_solver,
        initial_guesses=args.multistart.split(","),
    ).resolved()
    _print_totals(spec, _solve_both(spec))


if __name__ == "__main__":
    main()
