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
    ann = next(e for e in version.artifact_files if e.table == "ann" and e.path.endswith(".runs.json"))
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


# --- queries are bounded -------------------------------------------------------------------------


def _error_line(code, err, expect=2) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == expect and len(lines) == 1, (code, err[-600:])
    return lines[0]


def test_a_query_is_bounded_in_rows_time_and_memory(built, monkeypatch):
    code, out, err = run_cli(["query", "SELECT * FROM range(100000000)", "--root", str(built), "--json"])
    assert code == 0 and len(json.loads(out)) == 10_000 and "truncated at 10000 rows" in err
    code, out, err = run_cli(["query", "SELECT * FROM range(30)", "--root", str(built), "--limit", "7"])
    assert code == 0 and len(out.strip().splitlines()) == 2 + 7 and "truncated at 7" in err
    code, out, err = run_cli(["query", "SELECT * FROM range(30)", "--root", str(built), "--limit", "0", "--json"])
    assert code == 0 and len(json.loads(out)) == 30 and not err
    code, _, err = run_cli(
        ["query", "SELECT count(*) FROM range(100000000) a, range(1000) b", "--root", str(built), "--timeout", "1"]
    )
    assert "stopped after 1 s" in _error_line(code, err)
    monkeypatch.setenv("RTCACHE_QUERY_MEMORY", "100MB")
    code, _, err = run_cli(["query", "SELECT list(range) FROM range(100000000)", "--root", str(built)])
    assert "more memory than its limit of 100MB" in _error_line(code, err)


def test_a_query_sees_no_folder_not_even_a_temp_one(built, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / ".tmp").mkdir()
    (tmp_path / ".tmp" / "x.csv").write_text("a\n1\n")
    for sql in (
        "SELECT * FROM glob('.tmp/*')",
        "SELECT * FROM read_csv('.tmp/x.csv')",
        "SELECT current_setting('temp_directory') t",
    ):
        code, out, err = run_cli(["query", sql, "--root", str(built), "--json"])
        assert (code == 2 and "disabled" in err) or (code == 0 and json.loads(out) == [{"t": ""}]), (sql, out, err)


# --- small ones ----------------------------------------------------------------------------------


def test_encoder_names_cannot_reach_outside_the_model_dir(built, tmp_path):
    for name in ("clip..", "clip...", "clip./x", "clip.", "pixels..1"):
        code, _, err = run_cli(
            ["search", "--image", str(tmp_path / "x.png"), "--encoder", name, "--model-dir", str(tmp_path), "--root", str(built)]
        )
        line = _error_line(code, err)
        assert "name" in line or "unknown encoder" in line, line


def test_a_full_disk_is_the_environment_not_a_bug(tmp_path):
    import errno

    from flows.cli import EXIT_ENVIRONMENT, _environment_cause

    full = OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "lake" / "x.parquet"))
    assert _environment_cause(full) == f"{tmp_path / 'lake' / 'x.parquet'}: no space left on device (errno ENOSPC)"
    wrapped = RuntimeError(f"OSError: [Errno 28] No space left on device: '{tmp_path}/f' [while running 'Ingest/Write']")
    assert _environment_cause(wrapped) == f"{tmp_path}/f: no space left on device (errno ENOSPC)"
    assert _environment_cause(RuntimeError("KeyboardInterrupt [while running 'Ingest/Read']")) == "interrupted"
    assert _environment_cause(ValueError("a bug")) is None
    assert EXIT_ENVIRONMENT == 4


def test_a_full_disk_during_an_ingest_exits_4_naming_the_file(fixtures_dir, tmp_path, prefect_harness, monkeypatch):
    import errno
    import os

    from lake.checksums import HashingFile

    def full(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), self._out.name)

    monkeypatch.setattr(HashingFile, "write", full)  # every lake file is written through it
    root = tmp_path / "root"
    code, _, err = run_cli(["ingest", "--source", str(builder(fixtures_dir, A)), "--root", str(root)])
    line = _error_line(code, err, 4)
    assert "no space left on device" in line and str(root / "lake") in line, line
    assert not list_versions(root)


@pytest.mark.parametrize("point", ["ingest:unify", "ingest:staged"])
def test_ctrl_c_exits_130_saying_interrupted_wherever_it_lands(fixtures_dir, tmp_path, prefect_harness, point):
    import os
    import signal
    import subprocess
    import sys

    root = tmp_path / "root"
    env = {**os.environ, "PREFECT_API_URL": prefect_harness, "RTCACHE_KILL_AT": point, "RTCACHE_KILL_SIGNAL": "INT"}
    cmd = [sys.executable, "-m", "flows.cli", "ingest", "--source", str(builder(fixtures_dir, A)), "--root", str(root)]
    # a suite started in the background of a shell without job control inherits SIGINT ignored, and a
    # Python started with SIGINT ignored installs no KeyboardInterrupt handler: give the child the
    # default disposition a terminal's Ctrl-C finds
    done = subprocess.run(
        cmd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    lines = [line for line in done.stderr.splitlines() if line.startswith("rtcache")]
    assert done.returncode == 130 and lines == ["rtcache: interrupted"], (done.returncode, done.stderr[-800:])
    assert not list_versions(root)


def test_server_status_says_starting_while_a_start_holds_its_lock(tmp_path, monkeypatch):
    import fcntl

    from flows import server

    home = tmp_path / "prefect"
    home.mkdir()
    monkeypatch.setenv("PREFECT_HOME", str(home))
    assert server.status()["starting"] is False
    with open(home / server.LOCK, "a+") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)  # what a start holds until its server answers
        status = server.status()
        assert status["running"] is False and status["starting"] is True
    assert server.status()["starting"] is False


def test_the_project_names_its_license():
    import tomllib

    repo = Path(__file__).resolve().parents[2]
    assert "Apache License" in (repo / "LICENSE").read_text()[:200]
    assert tomllib.loads((repo / "pyproject.toml").read_text())["project"]["license"] == {"text": "Apache-2.0"}
