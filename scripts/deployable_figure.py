"""The README's figure: gap to J* against on-line time per step for every controller of a
``benchmarks/deployable.py --json`` run (figures.static.gap_against_time).

    python scripts/deployable_figure.py runs/deployable/val.json docs/results/deployable/gap_time.png
"""

import json
import sys
from pathlib import Path

from figures import static
from figures.data import controller_colour

run = json.loads(Path(sys.argv[1]).read_text())
rows_in, runtime = run["rows"], run["runtime"]
for row in rows_in:  # what a plant pays: the exported runtime, one scenario at a time
    if row["controller"].startswith("learned policy on a Kalman"):
        row["controller"] += " (OutputFeedback.step)"
        row["step_seconds"] = {key: runtime[key] for key in ("median_s", "p99_s", "mean_s")}
rows = [
    {
        "controller": row["controller"],
        "gap": row["gap"],
        "gap_low": row["gap_ci"][0],
        "gap_high": row["gap_ci"][1],
        "median_s": row["step_seconds"]["median_s"],
        "mean_s": row["step_seconds"]["mean_s"],
        "p99_s": row["step_seconds"]["p99_s"],
        "colour": controller_colour(row["controller"]),
        "n": row.get("scenarios", 100),
    }
    for row in rows_in
    if row["step_seconds"]["mean_s"] > 1e-6  # the replays take no measurable time
]
Path(sys.argv[2]).parent.mkdir(parents=True, exist_ok=True)
print(static.save_png(static.gap_against_time(rows, statistic="mean"), Path(sys.argv[2])))
