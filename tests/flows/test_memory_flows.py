"""The memory's life in production: the build flow, appends, reproducible versions, faults."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_IMAGE_SIZE, builder, edit_example, rewrite_records

from catalog.duck import connect, query
from catalog.versions import current_version, list_versions
from flows.cli import main as rtcache

BASE = ["bridge", "jaco_play"]
LAB = "bridge"  # appended "lab" episodes: new episodes of a dataset the memory holds
ENCODER = "pixels"
S = 40


@pytest.fixture(scope="module")
def lab_sources(tmp_path_factory) -> list[Path]:
    """Three batches of new bridge episodes (other seeds: other source identities)."""
    from transforms.fixtures import write_fixture

    out = tmp_path_factory.mktemp("lab")
    return [write_fixture(out / f"batch{i}", LAB, episodes=2, seed=10 + i, image_size=TEST_IMAGE_SIZE) for i in range(3)]


def _build(root, fixtures_dir, **kw):
    from flows.build_memory import build_memory_flow

    return build_memory_flow(
        sources=[str(builder(fixtures_dir, n)) for n in BASE], root=str(root), encoder=ENCODER, sample_size=S, **kw
    )


def _append(root, src, **kw):
    from flows.append_episodes import append_episodes_flow

    return append_episodes_flow(source=str(src), root=str(root), **kw)


@pytest.fixture(scope="module")
def built(fixtures_dir, tmp_path_factory, prefect_harness):
    root = tmp_path_factory.mktemp("built") / "root"
    return root, _build(root, fixtures_dir)


def _cli(args, prefect_harness, **env):
    e = {**os.environ, "PREFECT_API_URL": prefect_harness, **env}
    return subprocess.run([sys.executable, "-m", "flows.cli", *args], capture_output=True, text=True, env=e, timeout=300)


def test_build_flow_end_to_end_with_artifacts(built, prefect_harness):
    root, r = built
    assert r["created"] and r["version"] == "v3"  # ingest, embed, index
    assert set(r["stages_s"]) == {"ingest", "embed", "index", "publish_qdrant"}
    rows = {d["dataset"]: d for d in r["datasets"]}
    assert set(rows) == set(BASE) and all(rows[n]["episodes"] == 2 and rows[n]["frames"] > 0 for n in BASE)
    assert (
        r["qdrant"]["collections"][ENCODER]["points"] == query(root, "SELECT count(*) AS n FROM embeddings").to_pylist()[0]["n"]
    )
    assert "| dataset |" in r["report_markdown"] and r["version"] in r["report_markdown"]
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    with get_client(sync_client=True) as client:
        arts = client.read_artifacts(
            artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["rtcache-build-report", "rtcache-build-datasets"]))
        )
    assert {a.type for a in arts} >= {"markdown", "table"}


def test_unchanged_build_is_a_cheap_no_op(built, fixtures_dir):
    root, first = built
    t = time.perf_counter()
    again = _build(root, fixtures_dir)
    assert not again["created"] and again["version"] == first["version"] and again["content_hash"] == first["content_hash"]
    assert again["qdrant"].get("skipped") and len(list_versions(root)) == 3
    assert again["stages_s"]["index"] < first["stages_s"]["index"] + 1 and time.perf_counter() - t < 30


def test_build_reproduces_the_content_hash_on_a_fresh_root(built, fixtures_dir, tmp_path):
    _, first = built
    other = _build(tmp_path / "fresh", fixtures_dir, publish=False)
    assert other["content_hash"] == first["content_hash"]


@pytest.fixture
def memory(fixtures_dir, tmp_path, prefect_harness):
    root = tmp_path / "root"
    _build(root, fixtures_dir)
    return root


def _recomputed_centroids(root):
    con, _ = connect(root)
    try:
        got = {
            (r[0], r[1]): (r[2], np.asarray(r[3]))
            for r in con.execute("SELECT dataset, camera, count, vector FROM centroids").fetchall()
        }
        emb = con.execute("SELECT dataset, camera, vector FROM embeddings").fetchall()
    finally:
        con.close()
    want: dict = {}
    for ds, cam, vec in emb:
        for key in ((ds, cam), (ds, None)):
            want.setdefault(key, []).append(np.asarray(vec, np.float64))
    return got, {k: (len(v), np.mean(v, axis=0)) for k, v in want.items()}


def test_append_then_search_finds_the_new_frames_and_qdrant_follows(memory, lab_sources):
    from runtime.memory import Memory
    from warehouse.publish import qdrant_target, verify

    before = current_version(memory)
    r = _append(memory, lab_sources[0])
    assert r["created"] and r["parent"] == before.id and r["new_episodes"] == 2 and r["already_present"] == 0
    assert (
        r["dataset_totals"]["episodes_in"]
        == r["dataset_totals"]["episodes_ingested"] + r["dataset_totals"]["episodes_quarantined"]
    )
    qd = next(iter(r["published"].values()))
    assert (
        qd["incremental"]
        and qd["collections"][ENCODER]["points"]
        == query(
            memory,
            "SELECT count(*) AS n FROM embeddings e JOIN episodes p USING (dataset, episode_id) WHERE p.source LIKE '%batch0%'",
        ).to_pylist()[0]["n"]
    )
    assert verify(str(memory), current_version(memory), qdrant_target(str(memory)), None)["ok"]
    new = query(
        memory,
        """SELECT e.episode_id, e.step_id, e.camera, e.vector FROM embeddings e JOIN episodes p
                           USING (dataset, episode_id) WHERE p.source LIKE '%batch0%' ORDER BY 1, 2 LIMIT 3""",
    ).to_pylist()
    sampled = query(
        memory,
        """SELECT l.episode_id, l.step_id, l.camera, l.vector FROM local_index l JOIN episodes p
                               USING (dataset, episode_id) WHERE p.source LIKE '%batch0%' LIMIT 2""",
    ).to_pylist()
    assert sampled  # the fold let some new frames into the sample (bridge outgrew S, so not all)
    mem = Memory.open(str(memory), ENCODER)
    for mode, rows in (("filtered", new), ("hierarchical", sampled)):  # every new frame / the sampled ones
        for row in rows:
            hits, _ = mem.search(np.asarray(row["vector"], np.float32), k=5, m=2, mode=mode, camera=row["camera"])
            best = [h for h in hits if h.score >= hits[0].score - 1e-6]  # repeated frames tie
            assert (row["episode_id"], row["step_id"]) in {(h.episode_id, h.step_id) for h in best}, mode


def _ann_rows(root) -> dict:
    """{(dataset, camera): (set of (episode_id, step_id), number of segments)} of the ANN artifact;
    asserts no row is in two segments."""
    import pyarrow.parquet as pq

    out = {}
    for ds, cams in current_version(root).artifacts.ann[ENCODER].datasets.items():
        for cam, segs in cams.items():
            rows: list = []
            for seg in segs:
                t = pq.read_table(root / "lake" / seg["ids"])
                rows += list(zip(t.column("episode_id").to_pylist(), t.column("step_id").to_pylist()))
            assert len(rows) == len(set(rows)), (ds, cam)
            out[(ds, cam)] = (set(rows), len(segs))
    return out


def test_append_twice_is_idempotent(memory, lab_sources):
    first = _append(memory, lab_sources[0])
    n = len(list_versions(memory))
    second = _append(memory, lab_sources[0])
    assert not second["created"] and second["version"] == first["version"] and second["already_present"] == 2
    assert len(list_versions(memory)) == n
    # the same episodes under another source directory are recognised by their identity
    import shutil

    moved = memory.parent / "moved" / LAB / lab_sources[0].name
    shutil.copytree(lab_sources[0], moved)
    third = _append(memory, moved)
    assert not third["created"] and third["already_present"] == 2 and third["new_episodes"] == 0


def test_centroids_and_local_index_after_appends_equal_a_rebuild(memory, lab_sources):
    from flows.index import index_flow

    for src in lab_sources:
        _append(memory, src)
    got, want = _recomputed_centroids(memory)
    assert set(got) == set(want)
    for k, (n, mean) in want.items():
        assert got[k][0] == n and np.allclose(got[k][1], mean, atol=1e-9), k
    sample = query(memory, "SELECT dataset, camera, episode_id, step_id FROM local_index ORDER BY ALL").to_pylist()
    frames = {
        (r["dataset"], r["camera"], r["episode_id"], r["step_id"])
        for r in query(memory, "SELECT dataset, camera, episode_id, step_id FROM embeddings").to_pylist()
    }
    per_scope: dict = {}
    for r in sample:
        assert (r["dataset"], r["camera"], r["episode_id"], r["step_id"]) in frames  # within its dataset
        per_scope[(r["dataset"], r["camera"])] = per_scope.get((r["dataset"], r["camera"]), 0) + 1
    assert max(per_scope.values()) == S  # bridge outgrew S: the sample stays at S
    # the folded sample is exactly what a rebuild from scratch draws (seeded bottom-k is a reservoir)
    import shutil

    copy = memory.parent / "rebuilt"
    shutil.copytree(memory, copy)
    v = current_version(copy)
    doc = v.to_dict()
    doc["artifacts"]["index"][ENCODER]["built_from"] = []  # force the rebuild
    (copy / "lake" / "versions" / f"{v.seq:06d}.json").write_text(json.dumps(doc))
    index_flow(root=str(copy), encoder=ENCODER, sample_size=S)
    assert query(copy, "SELECT dataset, camera, episode_id, step_id FROM local_index ORDER BY ALL").to_pylist() == sample
    # the ANN segments (one per block from the build, one more per append) hold exactly the rebuild's rows
    folded_ann, rebuilt_ann = _ann_rows(memory), _ann_rows(copy)
    assert {k: rows for k, (rows, _) in folded_ann.items()} == {k: rows for k, (rows, _) in rebuilt_ann.items()}
    assert all(n == 1 for _, n in rebuilt_ann.values()) and any(n > 1 for _, n in folded_ann.values())
    # and so are the router's statistics (the folded sample against the folded centroid)
    folded = current_version(memory).artifacts.index[ENCODER].datasets
    rebuilt = current_version(copy).artifacts.index[ENCODER].datasets
    for ds, cams in rebuilt.items():
        for cam, st in cams.items():
            assert abs(folded[ds][cam]["route_mean"] - st["route_mean"]) < 1e-5, (ds, cam)
            assert abs(folded[ds][cam]["route_std"] - st["route_std"]) < 1e-5, (ds, cam)


def test_bad_episodes_in_an_append_are_quarantined_and_the_good_land(memory, lab_sources, tmp_path):
    import shutil

    src = tmp_path / "bad" / LAB / lab_sources[1].name
    shutil.copytree(lab_sources[1], src)

    def nan_action(feats):
        feats["steps/action/world_vector"].float_list.value[3] = float("nan")

    rewrite_records(src, lambda i, raw: edit_example(raw, nan_action) if i == 0 else raw)
    r = _append(memory, src)
    assert r["created"] and r["new_episodes"] == 1 and r["quarantined"] == 1
    q = query(memory, "SELECT reason FROM quarantine WHERE dataset = 'bridge'").to_pylist()
    assert len(q) == 1 and "non-finite" in q[0]["reason"]
    t = r["dataset_totals"]
    assert t["episodes_in"] == t["episodes_ingested"] + t["episodes_quarantined"]


@pytest.mark.parametrize("stage", ["append:staged", "append:before-commit", "commit:before-manifest"])
def test_killed_append_leaves_the_old_version_current_and_reruns(memory, lab_sources, prefect_harness, stage):
    before = current_version(memory)
    args = ["append", "--source", str(lab_sources[0]), "--root", str(memory), "--json"]
    out = _cli(args, prefect_harness, RTCACHE_KILL_AT=stage)
    assert out.returncode == -9, out.stderr[-2000:]
    assert current_version(memory).id == before.id
    assert query(memory, "SELECT count(*) AS n FROM episodes").to_pylist()[0]["n"] == 4
    out = _cli(args, prefect_harness)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout)
    assert r["created"] and r["parent"] == before.id and r["new_episodes"] == 2
    assert query(memory, "SELECT count(*) AS n FROM episodes").to_pylist()[0]["n"] == 6


def test_concurrent_appends_both_land(memory, lab_sources, prefect_harness):
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "flows.cli", "append", "--source", str(src), "--root", str(memory), "--json"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PREFECT_API_URL": prefect_harness},
        )
        for src in lab_sources[:2]
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-1500:] for o in outs]
    reports = [json.loads(o[0]) for o in outs]
    assert sorted(r["version"] for r in reports) == ["v4", "v5"] and all(r["new_episodes"] == 2 for r in reports)
    assert query(memory, "SELECT count(*) AS n FROM episodes WHERE dataset = 'bridge'").to_pylist()[0]["n"] == 6
    got, want = _recomputed_centroids(memory)
    assert all(got[k][0] == n for k, (n, _) in want.items())


def test_publish_target_down_fails_after_retries_then_publish_catches_up(memory, lab_sources, prefect_harness):
    from qdrant_client import QdrantClient

    from warehouse.publish import qdrant_target, verify

    holder = QdrantClient(path=str(memory / "qdrant"))  # holds the embedded store's lock: the target is "down"
    try:
        out = _cli(["append", "--source", str(lab_sources[0]), "--root", str(memory)], prefect_harness)
    finally:
        holder.close()
    assert out.returncode != 0 and len(out.stderr.strip().splitlines()) == 1, out.stderr[-1500:]
    assert "qdrant" in out.stderr.lower()
    v = current_version(memory)
    assert v.operation == "append"  # the lake version is committed
    assert not verify(str(memory), v, qdrant_target(str(memory)), None)["ok"]
    assert _cli(["publish", "--root", str(memory)], prefect_harness).returncode == 0
    assert verify(str(memory), v, qdrant_target(str(memory)), None)["ok"]


def test_pinned_versions_and_diff_through_the_cli(memory, lab_sources, capsys):
    _append(memory, lab_sources[0])
    capsys.readouterr()
    assert rtcache(["query", "SELECT count(*) AS n FROM episodes", "--root", str(memory), "--version", "v3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == [{"n": 4}]
    assert rtcache(["versions", "--root", str(memory), "--diff", "v3", "v4", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["datasets_changed"]["bridge"]["episodes_ingested"] == {"from": 2, "to": 4}
    assert d["tables"]["embeddings"]["files_added"] == 1 and d["inputs_added"][0]["dataset"] == "bridge"
    assert rtcache(["versions", "--root", str(memory), "--json"]) == 0
    lineage = json.loads(capsys.readouterr().out)
    assert [v["parent"] for v in lineage] == [None, "v1", "v2", "v3"] and lineage[-1]["operation"] == "append"


def test_prefect_deploy_all_registers_the_deployments(prefect_harness, tmp_path):
    repo = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PREFECT_API_URL": prefect_harness, "RTCACHE_REPO": str(repo)}
    prefect = [sys.executable, "-m", "prefect"]
    subprocess.run(
        [*prefect, "work-pool", "create", "rtcache-process", "--type", "process"],
        cwd=repo,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    out = subprocess.run(
        [*prefect, "--no-prompt", "deploy", "--all"], cwd=repo, env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        deps = {d.name: d for d in client.read_deployments()}
    assert {"build-memory-weekly", "append-episodes", "ingest"} <= set(deps)
    crons = [s.schedule.cron for s in deps["build-memory-weekly"].schedules]
    assert crons == ["0 3 * * 0"]
