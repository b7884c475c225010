"""The committed template of the store contract (storage/template.py): the store the code
creates agrees with it field by field, and the comparison names what differs."""

import json
import shutil
from pathlib import Path

import pytest

from storage import schema, template
from storage.store import ROOT_METADATA


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """The contract of a canonical store created by the code now."""
    url = tmp_path_factory.mktemp("template") / "campaign.zarr"
    template.canonical_store(str(url))
    return template.contract(url)


@pytest.fixture
def template_copy(tmp_path):
    copy = tmp_path / "campaign.zarr"
    shutil.copytree(template.TEMPLATE, copy)
    return copy


def edit_metadata(store: Path, name: str, change) -> None:
    file = store / ("" if name == template.ROOT_NAME else name) / ROOT_METADATA
    document = json.loads(file.read_text())
    change(document)
    file.write_text(json.dumps(document))


def test_the_store_the_code_creates_matches_the_committed_template(fresh):
    found = template.differences(template.contract(template.TEMPLATE), fresh)
    assert not found, template.report(found)


def test_the_template_holds_metadata_only():
    files = [path for path in template.TEMPLATE.rglob("*") if path.is_file()]
    assert files and all(path.name == ROOT_METADATA for path in files), sorted(map(str, files))


@pytest.mark.parametrize(
    ("name", "change", "field"),
    [
        ("x", lambda doc: doc.update(data_type="float32"), "x: data_type"),
        ("x", lambda doc: doc.update(dimension_names=["scenario", "step", "state"]), "x: dimension_names"),
        ("x", lambda doc: doc.update(shape=[6, 12, 4]), "x: shape"),
        ("cost", lambda doc: doc["chunk_grid"]["configuration"].update(chunk_shape=[2]), "cost: chunk_grid"),
        (
            "status",
            lambda doc: doc["codecs"][0]["configuration"].update(chunk_shape=[2]),
            "status: codecs[0].configuration.chunk_shape",
        ),
        ("start", lambda doc: doc.update(fill_value=0), "start: fill_value"),
        ("w", lambda doc: doc["attributes"].update(long_name="other"), "w: attributes.long_name"),
        ("/", lambda doc: doc["attributes"].update(schema_version=99), "/: attributes.schema_version"),
    ],
)
def test_a_template_that_disagrees_with_the_code_fails_naming_the_array_and_field(
    fresh, template_copy, name, change, field
):
    edit_metadata(template_copy, name, change)
    found = template.differences(template.contract(template_copy), fresh)
    assert len(found) == 1 and found[0].startswith(field), found
    message = template.report(found, template_copy)
    assert field in message and template.REGENERATE in message


def test_an_array_missing_from_either_side_is_named(fresh, template_copy):
    shutil.rmtree(template_copy / "cost")
    renamed = {**fresh, "cost_star": fresh["cost"]}
    found = template.differences(template.contract(template_copy), renamed)
    assert "cost: written by the code, not in the template" in found
    assert "cost_star: written by the code, not in the template" in found
    found = template.differences(template.contract(template.TEMPLATE), {k: v for k, v in fresh.items() if k != "x"})
    assert found[0] == "x: in the template, not written by the code"


def test_package_versions_are_not_the_contract_but_the_packages_recorded_are(fresh, template_copy):
    def versions(document, packages):
        document["attributes"]["written_by"] = json.dumps(packages)

    edit_metadata(template_copy, "/", lambda doc: versions(doc, dict.fromkeys(schema.PACKAGES_RECORDED, "0.0")))
    assert template.differences(template.contract(template_copy), fresh) == []
    edit_metadata(template_copy, "/", lambda doc: versions(doc, {"numpy": "1"}))
    assert [line.split(":")[:2] for line in template.differences(template.contract(template_copy), fresh)] == [
        ["/", " attributes.written_by"]
    ]


def test_writing_the_template_again_gives_the_same_bytes(tmp_path):
    written = template.write_template(tmp_path / "campaign.zarr")
    committed = sorted(path.relative_to(template.TEMPLATE) for path in template.TEMPLATE.rglob(ROOT_METADATA))
    assert sorted(path.relative_to(tmp_path / "campaign.zarr") for path in written) == committed
    for relative in committed:
        assert (tmp_path / "campaign.zarr" / relative).read_bytes() == (template.TEMPLATE / relative).read_bytes()
