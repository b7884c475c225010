"""Where a certificate's failures come from: the exported controller's worst loops of a
``mpc-factory certify`` run again beside the same policy on the true (x, w) (the oracle) and
the nominal replay.  An oracle near J* where the controller is far says the estimate, not
the policy, is what fails.

    python scripts/certificate_tail.py CERTIFY_OUT CONTROLLER_DIR [--worst 8]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from closed_loop.baselines import REPLAY, LearnedFeedback, run_baselines
from closed_loop.features import FeatureMap
from learning.export import load_controller
from plants.model import get_model
from storage.store import TrajectoryStore, load_here

EXPORTED = "exported controller"


def worst_scenarios(out: Path, count: int) -> list[int]:
    """The ``count`` scenarios of the largest gap of the exported controller in the run's records."""
    gaps: dict[int, float] = {}
    for path in (out / "chunks").glob("*.json"):
        record = json.loads(path.read_text())
        name = next((n for n in record["cost"] if n.startswith(EXPORTED)), None)
        if name is None:
            continue
        j_star = np.asarray(record["J_ideal"])
        gap = (np.asarray(record["cost"][name]) - j_star) / np.abs(j_star)
        gaps.update(zip(record["scenario"], gap.tolist(), strict=True))
    return sorted(gaps, key=lambda s: -gaps[s])[:count]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the certify run's --out")
    parser.add_argument("controller", help="the exported controller's directory")
    parser.add_argument("--worst", type=int, default=8)
    args = parser.parse_args()
    scenarios = worst_scenarios(args.out, args.worst)
    ideal = load_here(TrajectoryStore(str(args.out / "stores" / "ideal.zarr")).dataset()).sel(scenario=scenarios)
    nominal = load_here(TrajectoryStore(str(args.out / "stores" / "nominal.zarr")).dataset()).sel(scenario=scenarios)
    controller = load_controller(args.controller)
    horizon = ideal.sizes["time"] - 1
    feedbacks = [
        LearnedFeedback("exported", controller, 0, feature_map=controller.feature_map),
        LearnedFeedback("oracle", controller, 0, feature_map=FeatureMap("state+w+clock")),
    ]
    runs = run_baselines(
        get_model(ideal.attrs["model"]),
        ideal["x0"].values,
        ideal["w"].values,
        ideal["u"].values[:, :horizon],
        nominal["u"].values[:, :horizon],
        feedbacks,
        horizon=horizon,
        with_nmpc=False,
    ).results
    j_star = ideal["cost"].values
    print("scenario", " ".join(f"{s:>6}" for s in scenarios))
    for name in ("exported", "oracle", REPLAY):
        gaps = (runs[name].cost - j_star) / np.abs(j_star)
        print(f"{name:>8}", " ".join(f"{g:6.1%}" for g in gaps))


if __name__ == "__main__":
    main()
