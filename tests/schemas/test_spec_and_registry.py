"""The spec format (JSON/YAML, JSON Schema) and the registry built from it."""

import json

import pytest

from schemas.errors import RTCacheError
from schemas.spec import SPEC_SCHEMA_PATH, load_spec_file, spec_from_dict
from transforms.registry import REGISTRY_PATH, registry, resolve_specs

LAB = {
    "name": "my_lab_reach",
    "hz": 5,
    "cameras": {"front": "image", "wrist": "wrist_image"},
    "language": "language_instruction",
    "action": {
        "kind": "eef_delta",
        "translation": {"key": "action", "start": 0},
        "rotation": {"key": "action", "start": 3, "repr": "euler"},
        "gripper": {"key": "action", "index": 6, "convention": "open_is_1"},
    },
}


def test_issue_example_spec_parses_from_json_and_yaml(tmp_path):
    import yaml

    (tmp_path / "s.json").write_text(json.dumps(LAB))
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(LAB))
    a = load_spec_file(tmp_path / "s.json")
    b = load_spec_file(tmp_path / "s.yaml")
    assert a == b
    assert a.action.rotation.repr == "euler" and a.action.gripper.index == 6
    assert a.filter_reason is None
    assert spec_from_dict(a.to_dict()) == a


def test_bad_spec_names_the_file_and_the_field(tmp_path):
    bad = json.loads(json.dumps(LAB))
    bad["action"]["rotation"]["repr"] = "matrix"
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(RTCacheError, match=r"bad.json.*action/rotation/repr"):
        load_spec_file(tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(RTCacheError, match="broken.json: cannot parse"):
        load_spec_file(tmp_path / "broken.json")
    with pytest.raises(RTCacheError, match="not found"):
        load_spec_file(tmp_path / "missing.json")


def test_non_joint_spec_needs_action_parts():
    bad = {**LAB, "action": {"kind": "eef_delta"}}
    with pytest.raises(RTCacheError, match="translation"):
        spec_from_dict(bad)
    joint = spec_from_dict({**LAB, "action": {"kind": "joint"}})
    assert "joint" in joint.filter_reason


def test_registry_covers_every_shared_dataset(shared_dir):
    facts = json.loads((shared_dir / "oxe_datasets.json").read_text())["datasets"]
    reg = registry()
    for f in facts:
        name = f["name"].split(" (")[-1].rstrip(")") if "(" in f["name"] else f["name"]
        assert name in reg, name
        spec = reg[name]
        assert spec.hz == f["hz"], name
        assert set(spec.cameras.values()) <= set(f["image_keys"]), name
    assert reg["language_table"].filter_reason and reg["toto"].filter_reason
    assert reg["berkeley_cable_routing"].action.kind == "eef_velocity"
    assert reg["ucsd_kitchen_dataset_converted_externally_to_rlds"].action.kind == "eef_abs"
    assert reg["furniture_bench_dataset_converted_externally_to_rlds"].action.rotation.repr == "quat"


def test_registry_rows_validate_against_the_shipped_json_schema():
    import jsonschema

    schema = json.loads(SPEC_SCHEMA_PATH.read_text())
    for row in json.loads(REGISTRY_PATH.read_text())["datasets"]:
        jsonschema.validate(row, schema)


def test_spec_overrides_registry_row():
    override = spec_from_dict({**LAB, "name": "bridge", "hz": 7})
    assert resolve_specs([override])["bridge"].hz == 7
    assert registry()["bridge"].hz == 5  # the registry itself is not mutated
    with pytest.raises(RTCacheError, match="two --spec"):
        resolve_specs([override, override])
