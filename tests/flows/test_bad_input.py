"""Bad input: per-episode problems are quarantined with a reason and the rest lands; whole-source
problems stop before anything is committed, with one line naming the path."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from conftest import builder, copy_builder, edit_example, rewrite_records, shard_paths

from catalog.duck import query
from catalog.versions import list_versions
from schemas.errors import SourceError
from transforms.registry import registry

BASE = "austin_buds_dataset_converted_externally_to_rlds"


def _ingest(root, sources, specs=()):
    from flows.ingest import ingest_flow

    return ingest_flow(sources=[str(s) for s in sources], specs=[str(s) for s in specs], root=str(root))


def _damaged(fixtures_dir, tmp_path):
    return copy_builder(builder(fixtures_dir, BASE), tmp_path / "src")


def _quarantine(root):
    return query(root, "SELECT reference, reason FROM quarantine ORDER BY reference").to_pylist()


def _record_offsets(shard):
    import struct

    data = shard.read_bytes()
    offsets, pos = [], 0
    while pos < len(data):
        (n,) = struct.unpack("<Q", data[pos : pos + 8])
        offsets.append((pos, n))
        pos += 16 + n
    return data, offsets


@pytest.mark.parametrize("damage,reason", [("flip", "bad data CRC"), ("truncate", "truncated record")])
def test_corrupt_or_truncated_shard_quarantines_lost_records(fixtures_dir, tmp_path, prefect_harness, damage, reason):
    src = _damaged(fixtures_dir, tmp_path)
    shard = shard_paths(src)[0]
    data, offsets = _record_offsets(shard)
    start, n = offsets[1]
    if damage == "flip":
        b = bytearray(data)
        b[start + 12 + n // 2] ^= 0xFF
        shard.write_bytes(bytes(b))
    else:
        shard.write_bytes(data[: start + 12 + n // 3])
    report = _ingest(tmp_path / "root", [src])
    d = report["datasets"][BASE]
    assert (d["episodes_in"], d["episodes_ingested"], d["episodes_quarantined"]) == (2, 1, 1)
    [q] = _quarantine(tmp_path / "root")
    assert q["reference"].endswith("#1") and reason in q["reason"]


def test_shard_shorter_than_dataset_info_is_accounted(fixtures_dir, tmp_path, prefect_harness):
    src = _damaged(fixtures_dir, tmp_path)
    shard = shard_paths(src)[0]
    data, offsets = _record_offsets(shard)
    shard.write_bytes(data[: offsets[1][0]])  # cut exactly at a record boundary
    d = _ingest(tmp_path / "root", [src])["datasets"][BASE]
    assert (d["episodes_ingested"], d["episodes_quarantined"]) == (1, 1)
    assert "missing record" in _quarantine(tmp_path / "root")[0]["reason"]


def _nan_action(feats):
    feats["steps/action"].float_list.value[10] = float("nan")


def _empty_steps(feats):
    for k in list(feats.keys()):
        if k.startswith("steps/"):
            kind = feats[k].WhichOneof("kind")
            del getattr(feats[k], kind).value[:]


def _bad_image(feats):
    feats["steps/observation/image"].bytes_list.value[2] = b"this is not an image"  # source step 2 = unified step 1 (20 Hz)


def _truncated_jpeg(feats):
    v = feats["steps/observation/wrist_image"].bytes_list.value
    v[0] = v[0][: len(v[0]) // 2]


@pytest.mark.parametrize(
    "edit,reason",
    [
        (lambda raw: b"\x0a\x03garbage that is no protobuf", "does not decode"),
        (lambda raw: edit_example(raw, _nan_action), "non-finite rotation action at step 1"),
        (lambda raw: edit_example(raw, _empty_steps), "empty episode"),
        (lambda raw: edit_example(raw, _bad_image), "undecodable image"),
        (lambda raw: edit_example(raw, _truncated_jpeg), "truncated JPEG"),
    ],
    ids=["undecodable-record", "nan-action", "empty-episode", "undecodable-image", "truncated-jpeg"],
)
def test_bad_record_is_quarantined_and_the_rest_lands(fixtures_dir, tmp_path, prefect_harness, edit, reason):
    src = _damaged(fixtures_dir, tmp_path)
    rewrite_records(src, lambda i, raw: edit(raw) if i == 0 else raw)
    d = _ingest(tmp_path / "root", [src])["datasets"][BASE]
    assert (d["episodes_in"], d["episodes_ingested"], d["episodes_quarantined"]) == (2, 1, 1)
    [q] = _quarantine(tmp_path / "root")
    assert reason in q["reason"] and q["reference"].endswith("#0")


def _spec_file(tmp_path, **action_changes):
    spec = registry()[BASE].to_dict()
    for part, change in action_changes.items():
        if part == "cameras":
            spec["cameras"] = change
        else:
            spec["action"][part].update(change)
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    return path


@pytest.mark.parametrize(
    "changes,reason",
    [
        ({"translation": {"key": "action_missing"}}, "key 'action_missing': no such step feature (did you mean action?)"),
        ({"cameras": {"front": "no_such_image"}}, "camera front 'observation/no_such_image': no such step feature"),
        (
            {"rotation": {"repr": "quat", "start": 4}},
            "rotation key 'action': holds 7 values (tensor float32 7); the spec reads up to value 8",
        ),
        (
            {"translation": {"start": 5}},
            "translation key 'action': holds 7 values (tensor float32 7); the spec reads up to value 8",
        ),
    ],
    ids=["missing-action-key", "missing-image-key", "rotation-too-wide", "translation-out-of-range"],
)
def test_spec_that_does_not_fit_the_data_is_refused_before_any_work(fixtures_dir, tmp_path, prefect_harness, changes, reason):
    """A spec naming a key the builder's features.json lacks, or more values than it holds, is refused
    (exit 2, the key and the closest real one named) before anything runs: it used to commit a version
    whose every episode was quarantined."""
    spec = _spec_file(tmp_path, **changes)
    with pytest.raises(SourceError) as refused:
        _ingest(tmp_path / "root", [builder(fixtures_dir, BASE)], [spec])
    assert reason in str(refused.value) and "features.json" in str(refused.value)
    assert list_versions(tmp_path / "root") == []


def test_unknown_dataset_and_non_builder_dir_stop_before_commit(fixtures_dir, tmp_path, prefect_harness):
    unknown = copy_builder(builder(fixtures_dir, BASE), tmp_path / "src", name="some_lab_dataset")
    with pytest.raises(SourceError, match="some_lab_dataset.*no registry entry and no --spec"):
        _ingest(tmp_path / "root", [builder(fixtures_dir, "bridge"), unknown])
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "notes.txt").write_text("hello")
    with pytest.raises(SourceError, match="not a tfds builder directory"):
        _ingest(tmp_path / "root", [tmp_path / "plain"])
    assert list_versions(tmp_path / "root") == []


def test_missing_shard_is_a_source_error(fixtures_dir, tmp_path, prefect_harness):
    src = _damaged(fixtures_dir, tmp_path)
    shard_paths(src)[0].unlink()
    with pytest.raises(SourceError, match="shard listed in dataset_info.json is missing"):
        _ingest(tmp_path / "root", [src])


def test_cli_prints_one_line_and_exits_non_zero(tmp_path, prefect_harness):
    env = {**os.environ, "PREFECT_API_URL": prefect_harness}
    (tmp_path / "plain").mkdir()
    out = subprocess.run(
        [sys.executable, "-m", "flows.cli", "ingest", "--source", str(tmp_path / "plain"), "--root", str(tmp_path / "root")],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert out.returncode == 2
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert lines == [
        f"rtcache: error: {tmp_path / 'plain'}: not a tfds builder directory (no dataset_info.json here or in a version folder below)"
    ], out.stderr
    assert not (tmp_path / "root" / "lake" / "versions").exists()
