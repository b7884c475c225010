"""The store contract, committed: the metadata of one canonical campaign store, and the
comparison that fails when the code and the committed template disagree (as dynamical.org's
reformatters commits each dataset's ``templates/latest.zarr`` beside its code).

What: every ``zarr.json`` :meth:`storage.store.TrajectoryStore.create` writes for
``CANONICAL_SPEC`` chunked by ``CANONICAL_CHUNK_SIZE`` — the names, dims, shapes, dtypes,
chunk grids, shards and codecs, fill values and attributes of every array, and the
store's attributes.  Creation also writes the chunks of the coordinates (``scenario``,
``time``, ``state``, ...); the template leaves them out: their bytes are zstd's output of
one library build, not the contract, and their values are the plant's names and the
campaign's time grid, which the plants' and the store's own tests check.  So the template
is text only and a change of the contract is a readable diff in review.

Where: ``storage/templates/campaign.zarr``, beside ``store.py`` and ``schema.py`` that
define the contract, so the code and its template change in one folder of one commit.  It
is read from a checkout (the tests, this module's command), not installed as package data.

Regenerate after a change of the contract (in the same commit)::

    python -m storage.template --write

Without ``--write`` the command compares and exits 1 listing each array and field that
differs (``tests/storage/test_template.py`` runs the same comparison).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

from optimal_control.campaign import CampaignSpec
from storage.store import ROOT_METADATA, TrajectoryStore

TEMPLATE = Path(__file__).resolve().parent / "templates" / "campaign.zarr"
REGENERATE = "python -m storage.template --write"

#: The smallest campaign that shows every part of the layout: a built-in plant with states,
#: inputs, outputs and parameters, and two work units, the last one short (6 = 4 + 2).
CANONICAL_SPEC: dict[str, Any] = {"model": "cstr", "n_scenarios": 6, "seed": 0, "horizon": 10}
CANONICAL_CHUNK_SIZE = 4

#: Root attributes that hold a JSON object of package versions (``schema.writer_versions``):
#: the versions change with every upgrade, so the template and the comparison keep only
#: which packages are recorded, each version replaced by ``VERSION_PLACEHOLDER``.
VERSION_ATTRS = ("written_by",)
VERSION_PLACEHOLDER = "<version of the writer>"

ROOT_NAME = "/"


def canonical_store(url: str) -> TrajectoryStore:
    """A fresh store of the canonical campaign at ``url``, as the code creates it now."""
    return TrajectoryStore.create(url, CampaignSpec(**CANONICAL_SPEC), chunk_size=CANONICAL_CHUNK_SIZE)


def stable_metadata(document: dict) -> dict:
    """A ``zarr.json`` document less what varies between runs: the package versions."""
    attributes = document.get("attributes")
    if not isinstance(attributes, dict):
        return document
    stable = dict(attributes)
    for name in VERSION_ATTRS:
        if isinstance(stable.get(name), str):
            packages = json.loads(stable[name])
            stable[name] = json.dumps(dict.fromkeys(packages, VERSION_PLACEHOLDER), sort_keys=True)
    return {**document, "attributes": stable}


def metadata_documents(path: Path) -> dict[str, dict]:
    """Array name (``ROOT_NAME`` for the group) -> its parsed, stable ``zarr.json``."""
    documents = {}
    for file in sorted(path.rglob(ROOT_METADATA)):
        folder = file.parent.relative_to(path).as_posix()
        documents[ROOT_NAME if folder == "." else folder] = stable_metadata(json.loads(file.read_text()))
    return documents


def contract(path: Path) -> dict[str, dict]:
    """The store contract of the store at ``path``: :func:`metadata_documents`, the root's
    consolidated metadata cut to its members' names (each member's own document holds the
    same fields, compared once there)."""
    documents = metadata_documents(path)
    root = documents.get(ROOT_NAME, {})
    consolidated = root.get("consolidated_metadata")
    if isinstance(consolidated, dict) and isinstance(consolidated.get("metadata"), dict):
        members = sorted(consolidated["metadata"])
        documents[ROOT_NAME] = {**root, "consolidated_metadata": {**consolidated, "metadata": members}}
    return documents


def flattened(value: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts and lists of dicts as ``{"codecs[0].configuration.chunk_shape": ...}``."""
    if isinstance(value, dict):
        items = [(f"{prefix}.{key}" if prefix else str(key), item) for key, item in value.items()]
    elif isinstance(value, list) and any(isinstance(item, dict | list) for item in value):
        items = [(f"{prefix}[{index}]", item) for index, item in enumerate(value)]
    else:
        return {prefix: value}
    fields: dict[str, Any] = {}
    for name, item in items:
        fields.update(flattened(item, name))
    return fields


def differences(template: dict[str, dict], code: dict[str, dict]) -> list[str]:
    """Each array and field where the contract of the code differs from the template's."""
    found = []
    for name in sorted(set(template) | set(code)):
        if name not in code:
            found.append(f"{name}: in the template, not written by the code")
            continue
        if name not in template:
            found.append(f"{name}: written by the code, not in the template")
            continue
        expected, actual = flattened(template[name]), flattened(code[name])
        for field in sorted(set(expected) | set(actual)):
            if expected.get(field, "<absent>") != actual.get(field, "<absent>"):
                template_value, code_value = expected.get(field, "<absent>"), actual.get(field, "<absent>")
                found.append(f"{name}: {field}: template {template_value!r}, code {code_value!r}")
    return found


def report(found: list[str], template: Path = TEMPLATE) -> str:
    """What a failed comparison says: where, what differs, and how to regenerate."""
    lines = "\n".join(f"  {line}" for line in found)
    return (
        f"the store the code creates differs from the committed template {template} "
        f"in {len(found)} field(s):\n{lines}\n"
        f"If the change of the store contract is meant, regenerate the template with "
        f"`{REGENERATE}` and commit it with the change (docs/architecture.md, the store contract)."
    )


def fresh_contract() -> dict[str, dict]:
    """The contract of a canonical store the code creates now, in a temporary directory."""
    with tempfile.TemporaryDirectory(prefix="mpc-factory-contract-") as scratch:
        built = Path(scratch) / "campaign.zarr"
        canonical_store(str(built))
        return contract(built)


def write_template(target: Path = TEMPLATE) -> list[Path]:
    """Replace ``target`` with the metadata of a fresh canonical store (stable, sorted keys:
    the same code gives the same bytes); returns the files written."""
    written = []
    with tempfile.TemporaryDirectory(prefix="mpc-factory-template-") as scratch:
        built = Path(scratch) / "campaign.zarr"
        canonical_store(str(built))
        shutil.rmtree(target, ignore_errors=True)
        for name, document in metadata_documents(built).items():
            file = target / ("" if name == ROOT_NAME else name) / ROOT_METADATA
            file.parent.mkdir(parents=True, exist_ok=True)
            file.write_text(json.dumps(document, indent=2, sort_keys=True) + "\n")
            written.append(file)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m storage.template",
        description="Compare the store the code creates with the committed template of the store contract.",
    )
    parser.add_argument("--write", action="store_true", help=f"regenerate {TEMPLATE} instead of comparing")
    arguments = parser.parse_args(argv)
    if arguments.write:
        written = write_template()
        print(f"wrote {len(written)} metadata files under {TEMPLATE}")
        return 0
    found = differences(contract(TEMPLATE), fresh_contract())
    if found:
        print(report(found), file=sys.stderr)
        return 1
    print(f"the store the code creates matches {TEMPLATE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
