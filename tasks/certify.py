"""The certify stage as plain Python: an exported controller, the CE output NMPC and the
nominal replay in closed loop on fresh scenarios, each loop scored against J* and the
plant's bounds, and the certificates of :mod:`closed_loop.certification` written as
``certificate.json`` and ``certificate.md``.

A chunk of scenarios is one task on a Dask worker (:func:`run_chunk`); its record (costs,
bounds held) is a JSON file keyed by what it depends on, reused on a rerun.  A scenario's
closed loop depends on that scenario only, so the certificates do not depend on the
chunking or the workers.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from closed_loop.baselines import REPLAY, LearnedFeedback, NmpcSettings
from closed_loop.certification import bounds_held, certify, scores
from closed_loop.controllers import (
    CertaintyEquivalenceNmpc,
    Controller,
    Knowledge,
    OpenLoopReplay,
    simulate_controllers,
)
from storage.baselines import save_chunk
from tasks.baselines import cached_feedback, cached_machinery, paired_scenarios

CERTIFICATE_MD = "certificate.md"


def controller_digest(directory: str | Path) -> str:
    """SHA-256 over the controller directory's files (relative names and bytes, sorted)."""
    digest = hashlib.sha256()
    root = Path(directory)
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(root)).encode() + b"\0")
        digest.update(path.read_bytes())
    return digest.hexdigest()


def controller_name(directory: str | Path) -> str:
    return f"exported controller ({Path(directory).resolve().name})"


def _learned(directory: str, digest: str) -> LearnedFeedback:
    """The closed loop's view of the exported controller (its clock, if a window one has it)."""
    controller = cached_feedback(directory, digest)
    clock = bool(json.loads((Path(directory) / "controller.json").read_text()).get("training", {}).get("clock"))
    return LearnedFeedback(
        controller_name(directory),
        controller,
        controller.M,
        past_inputs=controller.past_inputs,
        clock=clock,
        feature_map=controller.feature_map,
    )


def run_chunk(
    ideal_url: str,
    nominal_url: str,
    scenarios: list[int],
    controller_dir: str,
    digest: str,
    nmpc: dict | None,
    directory: str,
    key: str,
) -> dict:
    """The exported controller and the nominal replay (and with ``nmpc``, NmpcSettings'
    fields, the CE output NMPC) on ``scenarios``; records each loop's cost and whether
    it held every state and input bound, under ``directory``; returns the record."""
    ideal, nominal, plant, (horizon, dt, substeps) = paired_scenarios(ideal_url, nominal_url, scenarios)
    controllers: list[Controller] = [
        _learned(controller_dir, digest).controller(),
        OpenLoopReplay(REPLAY, nominal["u"].values[:, :horizon], Knowledge(x0=True)),
    ]
    if nmpc is not None:
        settings = NmpcSettings(**nmpc)
        machinery = cached_machinery(plant.name, horizon, settings, dt, substeps)
        controllers.append(
            CertaintyEquivalenceNmpc(
                machinery.solvers, machinery.estimator, every=settings.every, name=settings.nmpc_names()[1]
            )
        )
    results = simulate_controllers(
        plant, controllers, ideal["x0"].values, ideal["w"].values, horizon=horizon, dt=dt, substeps=substeps
    )
    bounds = (plant.lower_state_bounds, plant.upper_state_bounds, plant.input_lower, plant.input_upper)
    record = {
        "controllers": list(results),  # the run's order (the record's keys are sorted)
        "scenario": [int(s) for s in scenarios],
        "J_ideal": ideal["cost"].values.tolist(),
        "cost": {name: r.cost.tolist() for name, r in results.items()},
        "bounds_held": {name: bounds_held(r.x, r.u, *bounds).tolist() for name, r in results.items()},
        "mean_step_seconds": {name: float(r.step_seconds.mean()) for name, r in results.items()},
    }
    save_chunk(directory, key, record)
    return record


def controller_certificates(records: list[dict], *, epsilon: float, delta: float, gap: float) -> list[dict]:
    """Every controller's certificate on the scenarios it ran (the records joined by
    scenario id), in the order the records name them."""
    names = list(dict.fromkeys(name for record in records for name in record["controllers"]))
    certificates = []
    for name in names:
        mine = [record for record in records if name in record["cost"]]
        order = np.argsort(np.concatenate([record["scenario"] for record in mine]))
        j = np.concatenate([record["cost"][name] for record in mine])[order]
        j_star = np.concatenate([record["J_ideal"] for record in mine])[order]
        held = np.concatenate([record["bounds_held"][name] for record in mine])[order]
        seconds = [record["mean_step_seconds"][name] * len(record["scenario"]) for record in mine]
        certificate = certify(name, scores(j, j_star, held), epsilon=epsilon, delta=delta, gap=gap).as_dict()
        certificate["mean_step_seconds"] = float(sum(seconds) / len(j))
        certificates.append(certificate)
    return certificates


def _percent(value: float | None) -> str:
    return "none" if value is None else f"{100 * value:.2f} %"


def certificate_markdown(document: dict) -> str:
    """``certificate.md``: the statement, then one row per controller."""
    epsilon, delta, gap = document["epsilon"], document["delta"], document["gap"]
    lines = [
        f"# Certificate of `{document['controller']['directory']}`",
        "",
        f"Controller SHA-256 `{document['controller']['sha256']}`; plant `{document['plant']}`; "
        f"{document['n_scenarios']} fresh scenarios of seed {document['sampling_law']['seed']} "
        f"(x0 uniform in X0, w = (1 + nu) w0, nu ~ N(0, sigma) truncated to w > 0), "
        f"horizon {document['sampling_law']['horizon']}.",
        "",
        f"Statement: {document['statement']}.  A loop fails when its gap to J* exceeds {gap:g} or a state or "
        f"input bound broke; up to {document['allowed_failures']} failures certify at these "
        f"{document['n_scenarios']} scenarios.",
        "",
        f"| controller | scenarios | failures (bounds broken) | certified at gap {gap:g}, "
        f"eps {epsilon:g}, delta {delta:g} | smallest eps certified | smallest gap certified | mean gap | "
        "max gap | mean step |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in document["controllers"]:
        lines.append(
            f"| {c['controller']} | {c['n_scenarios']} | {c['failures']} ({c['bound_violations']}) | "
            f"{'yes' if c['certified'] else 'no'} | {c['risk_bound']:.4f} | {_percent(c['smallest_certified_gap'])} | "
            f"{_percent(c['mean_gap'])} | {_percent(c['max_gap'])} | {1e3 * c['mean_step_seconds']:.3f} ms |"
        )
    lines += [
        "",
        "Smallest eps certified: the one-sided Clopper-Pearson bound on the failure rate at confidence 1 - delta; "
        "smallest gap certified: the smallest gamma with P(gap <= gamma and bounds held) >= 1 - eps at that "
        "confidence, from the same scenarios (an order statistic).  A controller run on fewer scenarios "
        "(the CE NMPC, when asked) has its own, weaker, eps.",
        "",
    ]
    return "\n".join(lines)
