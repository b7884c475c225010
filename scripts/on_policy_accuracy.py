"""Why aggregation does not halve the gap: the forest fitted on the campaign plus relabel
rounds 1..r, scored on round r+1's relabels (labels at states the controller visited, never
trained on) and on the validation campaign's optimal trajectories.

    .venv/bin/python scripts/on_policy_accuracy.py AGGREGATE_OUT STORES SEED LAST_ROUND

(M = 10, m = 200, 10 samples per relabel, as the aggregate run of the README.)
"""

import sys

import numpy as np


def main():
    from plants.model import get_model
    from storage.store import TrajectoryStore
    from storage.training import derive_training_set
    from tasks.aggregating import fit_on_union

    out, stores, seed, last = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])

    def load(url):
        return TrajectoryStore(url).load()

    train, ideal = load(f"{stores}/train.zarr"), load(f"{stores}/ideal.zarr")
    rounds = [load(f"{out}/stores/seed{seed}/round{r}.zarr") for r in range(1, last + 1)]
    bins = get_model("parallel_reactor").input_bins
    for used in range(0, last):
        c, n = fit_on_union(train, rounds[:used], M=10, m=200, learner="rf_classifier", seed=seed, relabel_m=10)
        held = rounds[used]
        on_policy = derive_training_set(held, 10, 10, bins=bins)  # next round's labels at the states it visits
        first = on_policy.k == held["switch_time"].sel(scenario=on_policy.scenario).values
        optimal = derive_training_set(ideal, 10, 200, bins=bins)

        def acc(ts, mask=None, c=c):
            return float(np.mean((c.predict(ts.features) == ts.targets)[mask if mask is not None else slice(None)]))

        print(
            f"trained on campaign + rounds 1..{used} ({n} samples): accuracy on round {used + 1}'s relabels "
            f"{acc(on_policy):.3f} (at the switch itself {acc(on_policy, first):.3f}); on the validation "
            f"campaign's optimal trajectories {acc(optimal):.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
