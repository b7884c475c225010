"""The committed template of the store contract (storage/template.py): the store the code
creates agrees with it field by field, the comparison names what differs, and
docs/architecture.md's store table lists the template's variables, coordinates and
attributes."""

import json
import re
import shutil
from pathlib import Path

import pytest

from storage import schema, template
from storage.store import ROOT_METADATA

ROOT = Path(__file__).resolve().parents[2]
ARCHITECTURE = ROOT / "docs" / "architecture.md"
CONTRACT_SECTION = "## The store contract"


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


# -- docs/architecture.md ---------------------------------------------------------------


def contract_section() -> list[str]:
    """The lines of docs/architecture.md's section on the store contract."""
    lines = ARCHITECTURE.read_text().splitlines()
    start = lines.index(CONTRACT_SECTION)
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    return lines[start + 1 : end]


def documented_variables(section: list[str]) -> dict[str, tuple[str, ...]]:
    """Variable -> dims of the section's first table (a row may name several variables)."""
    start = next(i for i, line in enumerate(section) if line.startswith("|"))
    rows = []
    for line in section[start + 2 :]:  # past the header and its separator
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return {
        name: tuple(dim.strip() for dim in dims.strip("()").split(","))
        for names, dims, *_ in rows
        for name in re.findall(r"`([^`]+)`", names)
    }


def documented_names(section: list[str], label: str) -> set[str]:
    """The code-formatted names of the sentence that begins with ``label`` in the section's
    paragraph that begins with "Coordinates", parenthesised remarks left out."""
    paragraphs = [" ".join(paragraph.split("\n")) for paragraph in "\n".join(section).split("\n\n")]
    paragraph = next(paragraph for paragraph in paragraphs if paragraph.startswith("Coordinates"))
    text = paragraph[paragraph.index(label) + len(label) :]
    sentence = re.split(r"\.(\s|$)", text, maxsplit=1)[0]
    return set(re.findall(r"`([^`]+)`", re.sub(r"\([^)]*\)", "", sentence)))


def template_members() -> tuple[dict[str, tuple[str, ...]], dict[str, tuple[str, ...]]]:
    """(data variables, coordinates) of the template, each name -> its dims."""
    arrays = {
        name: tuple(document["dimension_names"])
        for name, document in template.contract(template.TEMPLATE).items()
        if name != template.ROOT_NAME
    }
    coordinates = {name: dims for name, dims in arrays.items() if dims == (name,)}
    return {name: dims for name, dims in arrays.items() if name not in coordinates}, coordinates


def test_the_architecture_store_table_lists_the_templates_variables_and_dims():
    variables, _ = template_members()
    documented = documented_variables(contract_section())
    assert documented == variables, (
        f"{ARCHITECTURE.name}, {CONTRACT_SECTION[3:]!r}: the table's variables and dims must be the "
        f"template's ({template.TEMPLATE}); missing {sorted(set(variables) - set(documented))}, "
        f"not in the store {sorted(set(documented) - set(variables))}, other dims "
        f"{sorted(name for name in set(variables) & set(documented) if variables[name] != documented[name])}"
    )


def test_the_architecture_store_section_lists_the_templates_coordinates_and_attributes():
    section = contract_section()
    _, coordinates = template_members()
    attributes = template.contract(template.TEMPLATE)[template.ROOT_NAME]["attributes"]
    for label, expected in (("Coordinates", set(coordinates)), ("Attributes:", set(attributes))):
        documented = documented_names(section, label)
        assert documented == expected, (
            f"{ARCHITECTURE.name}, {CONTRACT_SECTION[3:]!r}: {label!r} must list the template's names "
            f"({template.TEMPLATE}); missing {sorted(expected - documented)}, not in the store "
            f"{sorted(documented - expected)}"
        )
