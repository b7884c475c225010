"""Round-0 levers (learner, n_q, M) scored on a *selection* cloud, never the validation
cloud: a directory with train.zarr and a separately drawn ideal.zarr / nominal.zarr (the
README's: `mpc-factory generate --n-scenarios 100 --seed 777 [--nominal-w]`).

    .venv/bin/python scripts/round0_levers.py DIR '[["rf_classifier", 500, 10], ["mlp_classifier", 500, 10]]'
"""

import json
import sys
import time


def main():
    from closed_loop.metrics import gap_to_ideal, recovered_advantage
    from storage import schema
    from storage.store import TrajectoryStore
    from tasks.aggregating import fit_on_union, validation_costs
    from tasks.evaluation import nominal_replay_costs

    root = sys.argv[1]
    train = TrajectoryStore(f"{root}/train.zarr").load()
    ideal = TrajectoryStore(f"{root}/ideal.zarr").load()
    nominal = TrajectoryStore(f"{root}/nominal.zarr").load()
    solved = schema.solved_mask(ideal["status"].values)
    ids = ideal["scenario"].values[solved]
    j_star = ideal["cost"].values[solved]
    j_rep = nominal_replay_costs(ideal, nominal, ids)
    print("replay gap", gap_to_ideal(j_rep, j_star).mean, flush=True)
    for learner, n_q, M in json.loads(sys.argv[2]):
        t = time.perf_counter()
        c, n = fit_on_union(train, [], M=M, m=200, learner=learner, seed=0, n_q=n_q)
        fit = time.perf_counter() - t
        _, j = validation_costs(c, ideal)
        g = gap_to_ideal(j, j_star)
        a = recovered_advantage(j, j_rep, j_star)
        print(
            f"{learner} n_q={n_q} M={M}: gap {100 * g.mean:.2f}% [{100 * g.ci[0]:.2f},{100 * g.ci[1]:.2f}] "
            f"adv over replay {100 * a.ratio_of_means:.1f}% diff {a.difference:.3f} "
            f"[{a.difference_ci[0]:.3f},{a.difference_ci[1]:.3f}] fit {fit:.0f}s",
            flush=True,
        )


if __name__ == "__main__":
    main()
