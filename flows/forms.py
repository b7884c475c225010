"""The flows' parameter forms as a control engineer reads them in the Prefect UI.

Prefect draws a deployment's form from the JSON schema of the flow's config.  Left to
pydantic, that schema titles fields by capitalising their names ("N Q", "W Sigma", "Dt")
and spells every optional field as ``anyOf [T, null]``, which the UI shows as a
``T | None`` toggle.  :func:`engineer_form` rewrites each config's schema as it is built:
titles in the paper's words and symbols, an optional scalar or list as its own type
(left empty, it keeps the config's default), and the plant as a choice of the plants
this server may run.  The configs themselves (validation, defaults) are unchanged.
"""

from __future__ import annotations

from typing import Any

#: Field name -> the form's title.  One table for every flow: a name means one thing.
FORM_TITLES: dict[str, str] = {
    # The campaign (optimal_control.campaign.CampaignSpec)
    "model": "Plant",
    "n_scenarios": "Scenarios (one NLP solve each)",
    "seed": "Seed",
    "horizon": "Horizon N (steps)",
    "dt": "Sampling period dt (model time units)",
    "substeps": "RK4 substeps per period",
    "w_sigma": "Uncertainty: relative std of w, per parameter",
    "nominal_w": "Nominal parameters only (w = w0)",
    "ipopt_options": "IPOPT options",
    "nlp_solver": "NLP solver",
    "fatrop_options": "fatrop options",
    "initial_guesses": "Initial guesses (multi-start)",
    # Where and how it runs
    "store": "Store (path or URL)",
    "chunk_size": "Scenarios per chunk",
    "storage_options": "Storage options (fsspec)",
    "workers": "Local Dask workers",
    "dask_address": "Dask scheduler address",
    "cluster": "Slurm cluster",
    # The paper's pipeline, the sweep and the relabel rounds
    "scale": "Scale",
    "out": "Output directory",
    "M": "Observation window M (past outputs)",
    "m": "Receding moves m",
    "m_values": "Receding moves m to sweep",
    "n_q": "Training scenarios n_q",
    "n_v": "Validation scenarios n_v",
    "baselines": "Also run every baseline controller",
    "baselines_every": "Baselines' NMPC re-solve period K (steps)",
    "dropout_rate": "Baselines under dropouts: rate of lost readings",
    "deployable_classes": "Deployable controller snaps u to the plant's classes",
    "train_store": "Training store (sampled w)",
    "ideal_store": "Ideal store (true w: J*)",
    "nominal_store": "Nominal store (w = w0)",
    "results": "Results directory",
    "learners": "Learners",
    "learner": "Learner",
    "seeds": "Learner seeds",
    "warmup": "Input before M + 1 outputs exist",
    "scores": "Accuracy scores",
    "export_controllers": "Export controllers to",
    "rounds": "Relabel rounds",
    "cloud_size": "Scenarios per round",
    "switch_stride": "Steps between switch times",
    "first_switch": "First switch time (step)",
    "cloud_seed": "Relabel clouds' seed",
    "relabel_samples": "Samples per relabel",
    "relabel_starts": "Relabel solves start from",
    # Slurm (flows.config.SlurmOptions)
    "kind": "Cluster kind",
    "jobs": "Slurm jobs",
    "cores": "Cores per job (one worker each)",
    "memory": "Memory per job",
    "walltime": "Walltime per job",
    "partition": "Partition (sbatch -p)",
    "account": "Account (sbatch -A)",
    "job_directives": "More sbatch options",
    "scheduler_host": "Scheduler host",
    "interface": "Network interface",
    "start_timeout": "Start timeout (s)",
    "log_directory": "Job log directory",
    "certificate_directory": "TLS certificate directory",
    "python": "Workers' Python",
    "worker_lifetime": "Worker lifetime",
}


def _without_null(prop: dict[str, Any]) -> dict[str, Any]:
    """``anyOf [T, null]`` as ``T`` itself, where ``T`` is a scalar, a list or a mapping.

    A nested section (a ``$ref``, as the Slurm cluster) keeps its toggle: choosing it or
    not is the question the form asks.  A default of null is dropped with the null branch:
    the field shows empty and, left so, the config's default applies.
    """
    branches = prop.get("anyOf")
    if not branches or len(branches) != 2 or {"type": "null"} not in branches:
        return prop
    (kept,) = [branch for branch in branches if branch != {"type": "null"}]
    if "$ref" in kept:
        return prop
    merged = {key: value for key, value in prop.items() if key != "anyOf"} | kept
    if merged.get("default", ...) is None:
        del merged["default"]
    return merged


def plant_choices() -> list[str]:
    """The plants a form offers: the registered ones and the ``module:attr`` plants this
    server's environment trusts (a form is not where code to import is chosen)."""
    from plants.model import available_models, trusted_models

    return [*available_models(), *sorted(trusted_models())]


def engineer_form(schema: dict[str, Any]) -> None:
    """Rewrite one config's JSON schema in place (pydantic's ``json_schema_extra`` hook)."""
    properties = schema.get("properties", {})
    for name, prop in list(properties.items()):
        prop = _without_null(prop)
        if name in FORM_TITLES:
            prop["title"] = FORM_TITLES[name]
        if name == "model" and prop.get("type") == "string":
            prop["enum"] = plant_choices()
            prop["description"] = (
                "Plant: one this server runs, a registered one (mpc-factory models) or a module:attr plant "
                "listed in MPC_FACTORY_TRUSTED_MODELS where the flows are served."
            )
        properties[name] = prop


def parameters_for_form(config) -> dict[str, Any]:
    """A config as a deployment's default parameters: its JSON values without the empty
    (None) fields, which the form shows as empty and the config fills in."""
    return config.model_dump(mode="json", exclude_none=True)
