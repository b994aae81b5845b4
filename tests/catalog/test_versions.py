"""Versions: reproducible content hashes, carried-over datasets, pinned queries, crash safety."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from conftest import builder, copy_builder

from catalog.duck import query
from catalog.versions import current_version, list_versions
from flows.cli import main as rtcache
from schemas.errors import RTCacheError

A = "jaco_play"
B = "bridge"
C = "language_table"


def _ingest(root, names, fixtures_dir):
    from flows.ingest import ingest_flow

    return ingest_flow(sources=[str(builder(fixtures_dir, n)) for n in names], root=str(root))


def test_same_inputs_give_the_same_hash_on_a_fresh_root_in_any_order(fixtures_dir, tmp_path, prefect_harness):
    one = _ingest(tmp_path / "one", [A, B, C], fixtures_dir)
    moved = copy_builder(builder(fixtures_dir, A), tmp_path / "elsewhere")  # same bytes, other path
    from flows.ingest import ingest_flow

    two = ingest_flow(
        sources=[str(builder(fixtures_dir, C)), str(builder(fixtures_dir, B)), str(moved)], root=str(tmp_path / "two")
    )
    assert one["content_hash"] == two["content_hash"]
    # one dataset at a time reaches the same content as all at once
    _ingest(tmp_path / "three", [A], fixtures_dir)
    _ingest(tmp_path / "three", [B], fixtures_dir)
    three = _ingest(tmp_path / "three", [C], fixtures_dir)
    assert three["content_hash"] == one["content_hash"] and three["version"] == "v3"


def test_reingest_is_a_no_op_and_changes_create_a_child_version(fixtures_dir, tmp_path, prefect_harness):
    root = tmp_path / "root"
    first = _ingest(root, [A, B], fixtures_dir)
    again = _ingest(root, [A, B], fixtures_dir)
    assert again["version"] == first["version"] and not again["created"]
    assert len(list_versions(root)) == 1
    # a different spec for B is a different input: a new version whose parent is v1; A carries over
    spec = tmp_path / "bridge.json"
    from transforms.registry import registry

    d = registry()[B].to_dict()
    d["hz"] = 10
    spec.write_text(json.dumps(d))
    from flows.ingest import ingest_flow

    child = ingest_flow(sources=[str(builder(fixtures_dir, B))], specs=[str(spec)], root=str(root))
    assert child["version"] == "v2" and child["parent"] == "v1" and child["content_hash"] != first["content_hash"]

    def counts(v):
        return {
            r["dataset"]: r["n"] for r in query(root, "SELECT dataset, count(*) AS n FROM steps GROUP BY dataset", v).to_pylist()
        }

    old, new = counts("v1"), counts("v2")
    assert old[A] == new[A]  # carried over untouched
    assert new[B] < old[B]  # 10 Hz instead of 5 Hz: half as many unified steps
    assert (
        query(root, "SELECT count(*) AS n FROM episodes", "v1").to_pylist()
        == query(root, "SELECT count(*) AS n FROM episodes", "v2").to_pylist()
    )


def test_cli_query_versions_and_pinning(fixtures_dir, tmp_path, prefect_harness, capsys):
    root = tmp_path / "root"
    _ingest(root, [A], fixtures_dir)
    _ingest(root, [B], fixtures_dir)
    capsys.readouterr()
    assert (
        rtcache(["query", "SELECT dataset, count(*) AS n FROM steps GROUP BY dataset ORDER BY 1", "--root", str(root), "--json"])
        == 0
    )
    rows = json.loads(capsys.readouterr().out)
    assert [r["dataset"] for r in rows] == [B, A] and all(r["n"] > 0 for r in rows)
    assert (
        rtcache(["query", "SELECT count(DISTINCT dataset) AS n FROM steps", "--root", str(root), "--json", "--version", "v1"])
        == 0
    )
    assert json.loads(capsys.readouterr().out) == [{"n": 1}]
    assert rtcache(["query", "SELECT jpeg FROM frames LIMIT 1", "--root", str(root), "--json"]) == 0
    import base64

    assert base64.b64decode(json.loads(capsys.readouterr().out)[0]["jpeg"])[:2] == b"\xff\xd8"
    assert rtcache(["versions", "--root", str(root), "--json"]) == 0
    versions = json.loads(capsys.readouterr().out)
    assert [v["id"] for v in versions] == ["v1", "v2"] and versions[1]["parent"] == "v1"
    for v in versions:
        assert {"id", "parent", "content_hash", "created", "inputs", "config_hash", "counts"} <= set(v)
    assert versions[0]["inputs"][0]["shards"][0]["sha256"]
    assert rtcache(["query", "SELECT 1", "--root", str(root), "--version", "v9"]) == 2
    assert "no version 'v9'" in capsys.readouterr().err


@pytest.mark.parametrize("stage", ["ingest:staged", "ingest:published", "commit:before-manifest"])
def test_killed_ingest_leaves_the_previous_version_current_and_reruns(fixtures_dir, tmp_path, prefect_harness, stage):
    root = tmp_path / "root"
    _ingest(root, [A], fixtures_dir)
    before = current_version(root)
    env = {**os.environ, "PREFECT_API_URL": prefect_harness, "RTCACHE_KILL_AT": stage}
    cmd = [sys.executable, "-m", "flows.cli", "ingest", "--source", str(builder(fixtures_dir, B)), "--root", str(root), "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == -9, out.stderr[-2000:]
    assert current_version(root).id == before.id and len(list_versions(root)) == 1
    assert query(root, "SELECT count(DISTINCT dataset) AS n FROM steps").to_pylist() == [{"n": 1}]
    env.pop("RTCACHE_KILL_AT")
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out.stdout)
    assert report["version"] == "v2" and report["parent"] == "v1"
    assert query(root, "SELECT count(DISTINCT dataset) AS n FROM steps").to_pylist() == [{"n": 2}]


def test_empty_root_is_a_clear_error(tmp_path):
    with pytest.raises(RTCacheError, match="no lake here"):
        query(tmp_path, "SELECT 1")


def test_typed_artifacts_are_the_manifest_json_exactly():
    """A manifest read into the typed records and written back is the same JSON (the content hash
    is computed from that shape), unknown keys of a newer writer are dropped on read, and the
    records are frozen: a draft cannot edit its parent's."""
    import dataclasses

    from catalog.artifacts import Artifacts, DatasetRecord

    doc = {
        "embeddings": {
            "pixels": {
                "dim": 4,
                "weights_hash": "w",
                "dtype": "float16",
                "tiny": False,
                "files": {"data/frames/dataset=a/part-1.parquet": "a"},
                "outputs": ["data/embeddings/dataset=a/part-2.parquet"],
            }
        },
        "index": {
            "pixels": {
                "sample_size": 10,
                "sampling": "random",
                "seed": 0,
                "clusters": 16,
                "built_from": ["data/embeddings/dataset=a/part-2.parquet"],
                "outputs": ["data/centroids/dataset=a/part-3.parquet"],
                "datasets": {"a": {"front": {"rows": 3, "frames": 3, "fraction": 1.0}}},
                "folded_appends": 2,
            }
        },
        "ann": {
            "pixels": {
                "params": {"connectivity": 32},
                "built_from": ["data/embeddings/dataset=a/part-2.parquet"],
                "datasets": {"a": {"front": [{"rows": 3, "vectors": "data/ann/x.f16.npy", "ids": "data/ann/x.ids.parquet"}]}},
            }
        },
    }
    arts = Artifacts.from_dict(doc)
    assert arts.to_dict() == doc and Artifacts.from_dict(arts.to_dict()) == arts
    assert arts.ann["pixels"].segments("a")[0]["rows"] == 3 and arts.index["pixels"].folded_appends == 2
    dropped = arts.without_datasets({"a"})
    assert dropped.embeddings["pixels"].outputs == () and dropped.ann["pixels"].datasets == {}
    assert arts.embeddings["pixels"].outputs  # the original is untouched
    record = DatasetRecord.from_dict(
        {
            "hz": 10.0,
            "kind": "eef_delta",
            "status": "ingested",
            "reason": None,
            "source": "s",
            "input_hash": "h",
            "spec_hash": "p",
            "episodes_in": 3,
            "episodes_ingested": 2,
            "episodes_duplicate": 1,
            "splits": ["train"],
            "a_future_field": 1,
        }
    )
    assert record.accounted_episodes() == 3 and record.splits == ("train",) and "a_future_field" not in record.to_dict()
    with pytest.raises(dataclasses.FrozenInstanceError):
        record.steps = 5
