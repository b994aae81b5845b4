"""Integrity you can prove (issue 25): checksummed lake files, repair by re-ingest, bounded queries,
no secret in any file, a warm runner that never misreports, and the small ones."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import builder, run_cli

from catalog.versions import current_version, list_versions

A, B = "jaco_play", "austin_buds_dataset_converted_externally_to_rlds"


def _flip_middle(path: Path, n: int = 16) -> None:
    """Silent corruption: n bytes in the middle of a file inverted, its size unchanged."""
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + n] = bytes(b ^ 0xFF for b in data[mid : mid + n])
    path.write_bytes(bytes(data))


def _verify(root: Path, *extra: str) -> tuple[int, dict]:
    code, out, err = run_cli(["verify", "--lake", "--root", str(root), "--json", *extra])
    return code, json.loads(out)


@pytest.fixture
def built(fixtures_dir, tmp_path, prefect_harness) -> Path:
    root = tmp_path / "root"
    code, _, err = run_cli(
        ["build", "--source", str(builder(fixtures_dir, A)), "--encoder", "pixels", "--no-publish", "--root", str(root)]
    )
    assert code == 0, err
    return root


def test_every_listed_file_carries_a_checksum_taken_as_it_was_written(built):
    import hashlib

    version = current_version(built)
    files = version.all_files()
    assert {e.table for e in version.artifact_files} == {"ann", "index"}
    assert files and all(len(e.sha256) == 64 for e in files)
    for entry in files:
        assert hashlib.sha256((built / "lake" / entry.path).read_bytes()).hexdigest() == entry.sha256, entry.path
    code, report = _verify(built)
    assert code == 0 and report["files_hashed"] == len(files) and report["files_without_checksum"] == 0


def test_a_flipped_byte_in_a_table_file_is_named_refused_as_a_parent_and_repaired(built, fixtures_dir):
    damaged = current_version(built).files("steps")[0]
    path = built / "lake" / damaged.path
    _flip_middle(path)
    code, report = _verify(built)
    assert code == 1 and [d["path"] for d in report["damaged_files"]] == [str(path)]
    assert "content changed" in report["damaged_files"][0]["problem"]
    assert _verify(built, "--quick")[0] == 0  # sizes only: the flip keeps the size
    n = len(list_versions(built))
    code, _, err = run_cli(["ingest", "--source", str(builder(fixtures_dir, B)), "--root", str(built)])
    assert code == 2 and damaged.path in err and "content changed" in err and "--repair" in err
    assert len(list_versions(built)) == n
    embeddings_before = current_version(built).files("embeddings")
    code, out, err = run_cli(["ingest", "--repair", "--root", str(built), "--json"])
    report = json.loads(out)
    assert code == 0, err
    assert report["repaired"] == [str(path)] and report["version"] == f"v{n}" and not report["created"]
    assert current_version(built).files("embeddings") == embeddings_before  # rewritten byte for byte: nothing dropped
    assert _verify(built)[0] == 0
    code, out, _ = run_cli(["ingest", "--repair", "--root", str(built), "--json"])
    assert code == 0 and json.loads(out)["nothing_damaged"]


def test_a_damaged_ann_file_is_named_and_rebuilt_by_repair_then_build(built, fixtures_dir):
    version = current_version(built)
    ann = next(e for e in version.artifact_files if e.table == "ann" and e.path.endswith(".f16.npy"))
    _flip_middle(built / "lake" / ann.path)
    code, report = _verify(built)
    assert code == 1 and report["damaged_files"][0]["path"] == str(built / "lake" / ann.path)
    code, out, err = run_cli(["ingest", "--repair", "--root", str(built), "--json"])
    assert code == 0, err
    assert json.loads(out)["derived_dropped"] == [A]
    code, _, err = run_cli(
        ["build", "--source", str(builder(fixtures_dir, A)), "--encoder", "pixels", "--no-publish", "--root", str(built)]
    )
    assert code == 0, err
    rebuilt = current_version(built)
    assert rebuilt.artifacts.ann["pixels"].segments(A) and _verify(built)[0] == 0


def test_a_commit_rehashes_the_files_it_carries_over_within_its_budget(built, fixtures_dir, monkeypatch):
    frames = current_version(built).files("frames")[0]
    _flip_middle(built / "lake" / frames.path)
    monkeypatch.setenv("RTCACHE_COMMIT_HASH_MB", "0")  # over budget: footers only, the flip goes unseen
    code, _, err = run_cli(["ingest", "--source", str(builder(fixtures_dir, B)), "--root", str(built)])
    assert code == 0, err
    assert _verify(built)[0] == 1  # verify --lake still names it
