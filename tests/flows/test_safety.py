"""Nothing a user types can corrupt the lake, escape ROOT or leak a secret: each probe of the safety
review (issue 18) as a test."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import builder, run_cli

from catalog.duck import query
from catalog.versions import current_version, list_versions
from transforms.registry import registry

A, B = "jaco_play", "austin_buds_dataset_converted_externally_to_rlds"


def _one_line_error(code, err, expect_code=2):
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == expect_code and len(lines) == 1 and len(lines[0]) <= 520, (code, err[-800:])
    return lines[0]


def _lake_snapshot(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted((root / "lake").rglob("*"))
        if p.is_file() and not p.name.startswith(".")
    }


@pytest.fixture
def lake(fixtures_dir, tmp_path, prefect_harness):
    root = tmp_path / "root"
    assert run_cli(["ingest", "--source", str(builder(fixtures_dir, A)), "--root", str(root)])[0] == 0
    return root


# --- 1. rtcache query is read-only and sandboxed -------------------------------------------------


def test_query_refuses_every_write_read_and_escape(lake, tmp_path):
    steps_file = next(str(lake / "lake" / e.path) for e in current_version(lake).files("steps"))
    before = _lake_snapshot(lake)
    probes = [
        f"COPY (SELECT 1 a, 2 b) TO '{lake}/lake/data' (FORMAT parquet, PARTITION_BY (a), OVERWRITE)",
        f"COPY (SELECT 1 AS x) TO '{steps_file}' (FORMAT parquet)",
        f"COPY (SELECT 1 AS x) TO '{lake}/lake/versions/000002.json' (FORMAT json)",
        "SELECT * FROM read_text('/etc/passwd')",
        f"SELECT * FROM read_parquet('{steps_file}')",
        f"SELECT * FROM query_table('{steps_file}')",
        f"COPY (SELECT 1) TO '{tmp_path}/out.csv'",
        f"ATTACH '{tmp_path}/x.db' AS x",
        f"EXPORT DATABASE '{tmp_path}/export'",
        "PRAGMA enable_profiling",
        f"SET profiling_output = '{tmp_path}/profile.txt'",
        "SET enable_external_access = true",
        "INSTALL httpfs",
        "LOAD httpfs",
        "SELECT count(*) FROM steps; SELECT 1",
        "CREATE TABLE t AS SELECT 1",
        "EXPLAIN ANALYZE SELECT 1",
    ]
    for sql in probes:
        code, _, err = run_cli(["query", sql, "--root", str(lake)])
        line = _one_line_error(code, err)
        assert line.startswith("rtcache: error: query"), (sql, line)
    assert _lake_snapshot(lake) == before  # not one byte of the lake changed
    assert not any(tmp_path.glob("out.csv")) and not (tmp_path / "x.db").exists() and not (tmp_path / "export").exists()
    assert len(list_versions(lake)) == 1
    # what a user is there for still works: one SELECT over the version's views
    code, out, _ = run_cli(["query", "SELECT dataset, count(*) AS n FROM steps GROUP BY ALL", "--root", str(lake), "--json"])
    assert code == 0 and json.loads(out)[0]["dataset"] == A
    code, out, _ = run_cli(
        [
            "query",
            "WITH s AS (SELECT * FROM steps) SELECT count(*) AS n FROM s JOIN episodes USING (dataset, episode_id)",
            "--root",
            str(lake),
            "--json",
        ]
    )
    assert code == 0 and json.loads(out)[0]["n"] > 0


# --- 2. names never escape ROOT ----------------------------------------------------------------


@pytest.mark.parametrize(
    "field,value",
    [("name", "../../x/ESCAPED"), ("name", "lab/reach"), ("name", ".hidden"), ("camera", "../../x/ESCAPED"), ("camera", "a/b")],
)
def test_names_that_would_escape_root_are_refused(fixtures_dir, tmp_path, prefect_harness, field, value):
    spec = registry()[A].to_dict()
    if field == "name":
        spec["name"] = value
    else:
        spec["cameras"] = {value: "image"}
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    root = tmp_path / "deep" / "er" / "root"
    code, _, err = run_cli(["ingest", "--source", str(builder(fixtures_dir, A)), "--spec", str(path), "--root", str(root)])
    line = _one_line_error(code, err)
    assert str(path) in line and "invalid dataset spec" in line
    assert not list(tmp_path.rglob("ESCAPED")) and not (root / "lake" / "versions").exists()


def test_paths_built_from_names_stay_under_their_folder(tmp_path):
    from lake.files import partition_dir, write_partition_file
    from schemas.errors import RTCacheError
    from schemas.names import inside

    for bad in ("../x", "a/b", ".x", "", "x" * 200):
        with pytest.raises(RTCacheError, match="invalid dataset name"):
            partition_dir("frames", bad)
    with pytest.raises(RTCacheError, match="path leaves"):
        inside(tmp_path, "../outside")
    (tmp_path / "link").symlink_to("/tmp")
    with pytest.raises(RTCacheError, match="path leaves"):
        inside(tmp_path, "link/x")
    with pytest.raises(RTCacheError):
        write_partition_file(
            tmp_path, "staging", "quarantine", "../../x", {"dataset": [], "source": [], "reference": [], "reason": []}, "k"
        )
    from transforms.encoders import encoder_parts

    with pytest.raises(RTCacheError, match="invalid encoder name"):
        encoder_parts("clip:../../x")


# --- 3. no credential is stored anywhere -------------------------------------------------------


def _grep(folder: Path, needle: bytes) -> list[str]:
    hits = []
    for p in folder.rglob("*"):
        if p.is_file():
            try:
                if needle in p.read_bytes():
                    hits.append(str(p))
            except OSError:
                pass
    return hits


def test_a_mongodb_password_is_stored_nowhere(fixtures_dir, tmp_path, prefect_harness, monkeypatch):
    from prefect.settings import get_current_settings

    monkeypatch.setenv("RTCACHE_RETRY_ATTEMPTS", "1")
    monkeypatch.setenv("RTCACHE_MONGO_TIMEOUT_MS", "200")
    secret = "s3cr3t-Pa55word"
    uri = f"mongodb://rtcache:{secret}@127.0.0.1:9/"
    root = tmp_path / "root"
    assert run_cli(["build", "--source", str(builder(fixtures_dir, A)), "--encoder", "pixels", "--root", str(root)])[0] == 0
    code, _, err = run_cli(["publish", "--root", str(root), "--mongo-uri", uri])
    line = _one_line_error(code, err)
    assert "mongodb://127.0.0.1:9/" in line and secret not in line
    lab = builder(fixtures_dir, "bridge")
    code, _, err = run_cli(["append", "--source", str(lab), "--root", str(root), "--mongo-uri", uri])
    line = _one_line_error(code, err)
    assert "landed" in line and "rtcache publish" in line and secret not in line
    monkeypatch.setenv("RTCACHE_MONGO_URI", uri)  # the environment route, too
    code, _, err = run_cli(["publish", "--root", str(root)])
    assert code == 2 and secret not in err
    db_url = get_current_settings().server.database.connection_url.get_secret_value()
    db = Path(db_url.split("///", 1)[1])
    assert db.is_file()
    for folder in (root, Path(os.environ["PREFECT_HOME"]), db.parent):
        assert _grep(folder, secret.encode()) == [], folder


# --- 4. a copied root is self-contained ---------------------------------------------------------


def test_a_copied_root_writes_its_own_store_and_never_the_originals(fixtures_dir, tmp_path, prefect_harness):
    from warehouse.publish import qdrant_target, verify
    from warehouse.qdrant import QdrantStore, collection_name

    root = tmp_path / "root"
    assert run_cli(["build", "--source", str(builder(fixtures_dir, A)), "--encoder", "pixels", "--root", str(root)])[0] == 0
    state = json.loads((root / "publish.json").read_text())
    assert list(state) == ["qdrant:local:qdrant"] and state["qdrant:local:qdrant"]["endpoint"] == "local:qdrant"
    copy = tmp_path / "copy"
    shutil.copytree(root, copy, symlinks=True)

    def points(r):
        store = QdrantStore(qdrant_target(str(r)))
        try:
            return store.count(collection_name("pixels"))
        finally:
            store.close()

    before = points(root)
    code, out, err = run_cli(["append", "--source", str(builder(fixtures_dir, "bridge")), "--root", str(copy), "--json"])
    assert code == 0, err
    assert points(root) == before and points(copy) > before
    assert verify(str(root), current_version(root), qdrant_target(str(root)), None)["ok"]
    assert verify(str(copy), current_version(copy), qdrant_target(str(copy)), None)["ok"]


def test_a_store_outside_the_root_is_refused_to_a_copy_until_published_explicitly(fixtures_dir, tmp_path, prefect_harness):
    root, ext = tmp_path / "root", tmp_path / "shared-qdrant"
    args = ["--encoder", "pixels", "--qdrant-path", str(ext)]
    assert run_cli(["build", "--source", str(builder(fixtures_dir, A)), *args, "--root", str(root)])[0] == 0
    copy = tmp_path / "copy"
    shutil.copytree(root, copy, symlinks=True)
    code, _, err = run_cli(["append", "--source", str(builder(fixtures_dir, "bridge")), "--root", str(copy)])
    line = _one_line_error(code, err)
    assert "landed" in line and f"belongs to the root at {root.resolve()}" in line
    code, _, err = run_cli(["verify", "--root", str(copy), "--qdrant-path", str(ext), "--json"])
    assert code == 1
    # taking it over is explicit; then the original is the one refused
    assert run_cli(["publish", "--root", str(copy), "--qdrant-path", str(ext)])[0] == 0
    assert run_cli(["verify", "--root", str(copy), "--qdrant-path", str(ext)])[0] == 0
    assert run_cli(["verify", "--root", str(root), "--qdrant-path", str(ext)])[0] == 1


# --- 5. never build on a broken version; repair by re-ingesting ------------------------------------


def test_a_damaged_version_is_refused_as_a_parent_reported_by_file_and_repaired(lake, fixtures_dir):
    damaged = current_version(lake).files("steps")[0]
    (lake / "lake" / damaged.path).unlink()
    n = len(list_versions(lake))
    code, _, err = run_cli(["ingest", "--source", str(builder(fixtures_dir, B)), "--root", str(lake)])
    line = _one_line_error(code, err)
    assert damaged.path in line and "missing" in line and f"rtcache ingest --source {builder(fixtures_dir, A)}" in line
    assert len(list_versions(lake)) == n
    code, out, _ = run_cli(["verify", "--lake", "--root", str(lake), "--json"])
    report = json.loads(out)
    assert code == 1 and [d["path"] for d in report["damaged_files"]] == [str(lake / "lake" / damaged.path)]
    code, out, _ = run_cli(["ingest", "--source", str(builder(fixtures_dir, A)), "--root", str(lake), "--json"])
    r = json.loads(out)  # same inputs, so the same content: the very files are rewritten, the version whole again
    assert code == 0 and r["repaired"] == [str(lake / "lake" / damaged.path)] and r["version"] == f"v{n}"
    assert run_cli(["verify", "--lake", "--root", str(lake)])[0] == 0
    assert run_cli(["ingest", "--source", str(builder(fixtures_dir, B)), "--root", str(lake)])[0] == 0


# --- 6. bounds ---------------------------------------------------------------------------------


def test_rates_are_bounded_and_an_overlong_episode_is_refused_before_it_is_resampled(fixtures_dir, tmp_path, prefect_harness):
    root = tmp_path / "root"
    spec = registry()[A].to_dict()
    for hz in (1e9, 0, -5, "abc"):
        path = tmp_path / "spec.json"
        path.write_text(json.dumps({**spec, "hz": hz}))
        code, _, err = run_cli(["ingest", "--source", str(builder(fixtures_dir, A)), "--spec", str(path), "--root", str(root)])
        assert "invalid dataset spec at hz" in _one_line_error(code, err)
    path.write_text(json.dumps({**spec, "hz": 0.01}))
    code, out, _ = run_cli(
        ["ingest", "--source", str(builder(fixtures_dir, A)), "--spec", str(path), "--root", str(root), "--json"]
    )
    d = json.loads(out)["datasets"][A]
    assert code == 0 and d["episodes_quarantined"] == d["episodes_in"] == 2 and d["steps"] == 0
    reasons = {r["reason"] for r in query(root, "SELECT reason FROM quarantine").to_pylist()}
    assert all("over the limit of 10000" in r for r in reasons)


# --- 7. malformed root files: one line naming the file ------------------------------------------


def test_malformed_root_files_are_one_line_naming_the_file(lake, tmp_path):
    manifest = lake / "lake" / "versions" / "000001.json"
    good = manifest.read_text()
    for bad in ('{"id": "v1"}', "not json at all", "[1, 2]"):
        manifest.write_text(bad)
        code, _, err = run_cli(["versions", "--root", str(lake)])
        line = _one_line_error(code, err)
        assert str(manifest) in line and "manifest" in line
        code, _, err = run_cli(["verify", "--lake", "--root", str(lake)])
        assert str(manifest) in _one_line_error(code, err)  # a broken root is bad input (2), not a mismatch (1)
    manifest.write_text(good)
    state = lake / "publish.json"
    for bad in ("{", '{"qdrant:local:qdrant": {"endpoint": "local:qdrant"}}', "[]"):
        state.write_text(bad)
        code, _, err = run_cli(["verify", "--root", str(lake)])
        assert str(state) in _one_line_error(code, err)
        n = len(list_versions(lake))
        code, _, err = run_cli(["append", "--source", str(builder_of(lake, "bridge")), "--root", str(lake)])
        assert str(state) in _one_line_error(code, err) and len(list_versions(lake)) == n  # refused before any commit
    state.unlink()
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text(
        "a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n"
        + "".join(f"{c}: &{c} [{', '.join([f'*{p}'] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi"))
    )
    code, _, err = run_cli(["ingest", "--source", str(builder_of(lake, A)), "--spec", str(bomb), "--root", str(lake)])
    assert "aliases are not allowed" in _one_line_error(code, err)


def builder_of(lake: Path, name: str) -> Path:
    """The fixtures folder the lake's first source came from (the session's fixtures)."""
    src = Path(current_version(lake).datasets[A].source)
    return src.parent.parent / name / src.name


# --- 8. gc removes what no version lists, never what one does --------------------------------------


def test_gc_removes_only_what_no_version_references(lake, fixtures_dir, prefect_harness):
    env = {**os.environ, "PREFECT_API_URL": prefect_harness, "RTCACHE_KILL_AT": "ingest:published"}
    cmd = [sys.executable, "-m", "flows.cli", "ingest", "--source", str(builder(fixtures_dir, B)), "--root", str(lake)]
    assert subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300).returncode == -9
    live = lake / "lake" / "staging" / f"123-{os.getpid()}"  # a running process's staging: kept
    live.mkdir(parents=True)
    dead = lake / "lake" / "staging" / "456-999999999"
    dead.mkdir()
    (dead / "x.parquet").write_bytes(b"x")
    code, out, _ = run_cli(["gc", "--dry-run", "--root", str(lake), "--json"])
    plan = json.loads(out)
    assert code == 0 and plan["files"] and all(f.startswith("data/") for f in plan["files"])
    # the killed run's staging and the dead one go, the live one stays
    assert "staging/456-999999999" in plan["folders"] and f"staging/123-{os.getpid()}" not in plan["folders"]
    assert len(plan["folders"]) == 2 and all((lake / "lake" / f).exists() for f in plan["files"])
    listed = {e.path for v in list_versions(lake) for es in v.tables.values() for e in es}
    assert not set(plan["files"]) & listed
    code, out, _ = run_cli(["gc", "--root", str(lake), "--json"])
    assert code == 0 and json.loads(out)["removed"] == len(plan["files"]) + len(plan["folders"])
    assert live.is_dir() and not dead.exists() and not any((lake / "lake" / f).exists() for f in plan["files"])
    assert run_cli(["verify", "--lake", "--root", str(lake)])[0] == 0
    assert all((lake / "lake" / p).is_file() for p in listed)
    assert json.loads(run_cli(["gc", "--dry-run", "--root", str(lake), "--json"])[1])["files"] == []
