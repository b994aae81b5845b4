"""Publishing and retrieval: idempotent Qdrant publish, hierarchical search against a brute-force
reimplementation, camera filtering, snippets, verify, unreachable stores; MongoDB when a URI is set."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import builder, run_cli

from catalog.duck import query
from schemas.errors import RTCacheError

NAMES = ["jaco_play", "bridge", "austin_buds_dataset_converted_externally_to_rlds", "taco_play"]


@pytest.fixture(scope="module")
def memory_root(fixtures_dir, prefect_harness, tmp_path_factory):
    from flows.embed import embed_flow
    from flows.index import index_flow
    from flows.ingest import ingest_flow

    root = tmp_path_factory.mktemp("mem")
    ingest_flow(sources=[str(builder(fixtures_dir, n)) for n in NAMES], root=str(root))
    embed_flow(encoder="pixels", root=str(root))
    index_flow(root=str(root), encoder="pixels", sample_size=15, sampling="random", seed=0)
    return root


def test_calibrated_and_subcentroid_routers_find_a_diverse_dataset_that_the_centroid_cosine_misses():
    """A query that is a frame of a diverse dataset (short centroid) ranks it below a tight,
    unrelated dataset by plain cosine; measured against each dataset's own spread, or by its
    best-matching sub-centroid, it ranks first."""
    from runtime.memory import Block, Memory

    rng = np.random.default_rng(0)
    dim = 32

    def unit(x):
        return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)

    diverse = unit(np.eye(dim)[:8] + rng.normal(0, 0.05, (8, dim)))  # 8 unrelated scenes
    tight_dir = unit(np.eye(dim)[0] + np.eye(dim)[8] + np.eye(dim)[9])
    tight = unit(tight_dir + rng.normal(0, 0.02, (40, dim)))
    blocks = [
        Block("diverse", "front", [f"d{i}" for i in range(8)], np.arange(8), diverse),
        Block("tight", "front", [f"t{i}" for i in range(40)], np.arange(40), tight),
    ]
    mem = Memory.from_blocks("synthetic", blocks, blocks)
    q = diverse[0]
    assert mem.top_datasets(q, 1, "front", "centroid") == ["tight"]
    assert mem.top_datasets(q, 1, "front", "calibrated") == ["diverse"]
    assert mem.top_datasets(q, 1, "front", "subcentroid") == ["diverse"]
    got, _ = mem.search(q, k=1, m=1, mode="hierarchical", camera="front")
    assert (got[0].dataset, got[0].episode_id) == ("diverse", "d0") and got[0].score > 0.99
    with pytest.raises(RTCacheError, match="unknown router"):
        mem.top_datasets(q, 1, "front", "nearest")


def test_index_artifact_records_each_samples_routing_statistics(memory_root):
    from catalog.versions import current_version
    from runtime.memory import Memory

    stats = current_version(memory_root).artifacts.index["pixels"].datasets
    mem = Memory.open(str(memory_root), "pixels")
    for ds, cams in stats.items():
        for cam, st in cams.items():
            assert 0.0 < st["route_mean"] <= 1.0 and st["route_std"] >= 0.0, (ds, cam)
            if cam == "_dataset":
                continue
            i = mem._cent_keys.index((ds, cam))
            own = mem._local_block(ds, cam).vectors @ mem._cent[i]
            assert abs(own.mean() - st["route_mean"]) < 1e-3 and abs(own.std() - st["route_std"]) < 1e-3


def _vectors(root, where=""):
    rows = query(root, f"SELECT dataset, episode_id, step_id, camera, vector FROM embeddings {where}").to_pylist()
    v = np.asarray([r["vector"] for r in rows], dtype=np.float32)
    return rows, v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize("router", ["centroid", "calibrated"])
def test_hierarchical_matches_a_brute_force_reimplementation(memory_root, router):
    from runtime.memory import Memory

    mem = Memory.open(str(memory_root), "pixels")
    cents = query(
        memory_root, "SELECT dataset, camera, vector FROM centroids WHERE camera = 'front' ORDER BY dataset"
    ).to_pylist()
    local = query(
        memory_root, "SELECT dataset, camera, episode_id, step_id, vector FROM local_index WHERE camera = 'front'"
    ).to_pylist()
    rows, vecs = _vectors(memory_root, "WHERE camera = 'front'")
    c = np.asarray([r["vector"] for r in cents])
    c = c / np.linalg.norm(c, axis=1, keepdims=True)
    # calibrated: each dataset's own sampled frames' cosine to its centroid, mean and spread
    spread = []
    for r, ci in zip(cents, c):
        own = np.asarray([x["vector"] for x in local if x["dataset"] == r["dataset"]], np.float64)
        own_cos = (own / np.linalg.norm(own, axis=1, keepdims=True)) @ ci
        spread.append((own_cos.mean(), max(own_cos.std(), 1e-3)))
    for qi in (0, 17, 40):
        q = vecs[qi]
        score = c @ q if router == "centroid" else np.asarray([(s - mu) / sd for s, (mu, sd) in zip(c @ q, spread)])
        top = [cents[i]["dataset"] for i in np.argsort(-score, kind="stable")[:2]]
        pool = [r for r in local if r["dataset"] in top]
        pv = np.asarray([r["vector"] for r in pool], dtype=np.float32)
        s = (pv / np.linalg.norm(pv, axis=1, keepdims=True)) @ q
        expected = sorted(
            ((float(s[i]), pool[i]["dataset"], pool[i]["episode_id"], pool[i]["step_id"]) for i in range(len(pool))),
            key=lambda x: -x[0],
        )[:7]
        assert mem.top_datasets(q, 2, "front", router) == top
        got, timing = mem.search(q, k=7, m=2, mode="hierarchical", camera="front", router=router)
        assert [(n.dataset, n.episode_id, n.step_id) for n in got] == [e[1:] for e in expected]
        np.testing.assert_allclose([n.score for n in got], [e[0] for e in expected], atol=1e-5)
        assert {"centroids", "local_knn"} <= set(timing)


def test_index_writes_ann_segments_that_open_memory_mapped_and_cover_every_frame_once(memory_root):
    import pyarrow.parquet as pq

    from catalog.versions import current_version
    from lake.ann import segment_rows
    from runtime.memory import Memory

    v = current_version(memory_root)
    ann = v.artifacts.ann["pixels"]
    frames = {
        (r["dataset"], r["camera"], r["episode_id"], r["step_id"])
        for r in query(memory_root, "SELECT dataset, camera, episode_id, step_id FROM embeddings").to_pylist()
    }
    seen = []
    for ds, cams in ann.datasets.items():
        for cam, segs in cams.items():
            for seg in segs:
                t = pq.read_table(memory_root / "lake" / seg["ids"])
                seen += [(ds, cam, e, s) for e, s in zip(t.column("episode_id").to_pylist(), t.column("step_id").to_pylist())]
                assert "vectors" not in seg and segment_rows(memory_root / "lake", seg).shape == (
                    seg["rows"],
                    v.artifacts.embeddings["pixels"].dim,
                )  # read in place from the embeddings files: the lake holds one copy of each vector
    assert len(seen) == len(set(seen)) and set(seen) == frames
    copies = [p for p in (memory_root / "lake").rglob("*.npy") if not p.name.endswith((".centres.npy", ".calib.npy"))]
    assert not copies  # neither the ANN segments nor the sample sidecars keep a copy of a vector
    assert all(
        "runs" in info for cams in v.artifacts.index["pixels"].datasets.values() for info in cams.values() if "ids" in info
    )
    mem = Memory.open(str(memory_root), "pixels")
    segs = mem._all_segments()
    parts = [p for ss in segs.values() for s in ss for p in getattr(s.vectors, "parts", [s.vectors])]
    assert all(isinstance(p, np.memmap) for p in parts)  # mapped, not copied
    for (ds, cam), ss in segs.items():  # the mapped rows are the embeddings' vectors, row for row
        want = query(
            memory_root,
            f"SELECT episode_id, step_id, vector FROM embeddings WHERE dataset = '{ds}' AND camera = '{cam}'",
        ).to_pylist()
        by_key = {(r["episode_id"], r["step_id"]): r["vector"] for r in want}
        for s in ss:
            eps, steps = s.ids()
            got = np.asarray(s.vectors, np.float32)
            expect = np.asarray([by_key[(eps[i], int(steps[i]))] for i in range(len(s))], np.float32)
            np.testing.assert_array_equal(got, expect)


def test_verify_lake_names_a_missing_ann_file(memory_root, tmp_path):
    import json

    from conftest import run_cli

    from catalog.versions import current_version

    copy = tmp_path / "copy"
    shutil.copytree(memory_root, copy)
    assert run_cli(["verify", "--lake", "--root", str(copy), "--json"])[0] == 0
    seg = next(iter(next(iter(current_version(copy).artifacts.ann["pixels"].datasets.values())).values()))[0]
    (copy / "lake" / seg["runs"]).unlink()
    code, out, _ = run_cli(["verify", "--lake", "--root", str(copy), "--json"])
    assert code == 1 and [d["path"] for d in json.loads(out)["damaged_files"]] == [str(copy / "lake" / seg["runs"])]


def test_exact_and_filtered_modes_and_camera_filter(memory_root):
    from runtime.memory import Memory

    mem = Memory.open(str(memory_root), "pixels")
    rows, vecs = _vectors(memory_root, "WHERE camera = 'wrist'")
    q = vecs[5]
    exact, _ = mem.search(q, k=10, mode="exact", camera="wrist")
    assert all(n.camera == "wrist" for n in exact)
    assert exact[0].score == pytest.approx(1.0, abs=1e-5)  # the query frame itself (or an identical one) comes first
    own = (rows[5]["dataset"], rows[5]["episode_id"], rows[5]["step_id"])
    assert own in [(n.dataset, n.episode_id, n.step_id) for n in exact if n.score > 1 - 1e-5]
    filtered, _ = mem.search(q, k=10, m=len(NAMES), mode="filtered", camera="wrist")
    assert [(n.dataset, n.episode_id, n.step_id) for n in filtered] == [(n.dataset, n.episode_id, n.step_id) for n in exact]
    anycam, _ = mem.search(q, k=40, mode="exact", camera=None)
    assert {n.camera for n in anycam} - {"wrist"}  # other viewpoints appear without the filter
    with pytest.raises(RTCacheError, match="unknown camera role 'side'"):
        mem.search(q, camera="side")
    with pytest.raises(RTCacheError, match="query vector has 5 dimensions"):
        mem.search(np.ones(5), camera="wrist")


def test_the_lake_record_store_groups_shuffled_steps_by_episode_in_step_order():
    """The columnar loader against a per-row reference: steps shuffled across interleaved episodes,
    one step without a state (NaN, so `state` answers None), an episode with none at all; a state of
    the wrong size is a clear error, not a wrong position."""
    import pyarrow as pa

    from runtime.records import LakeRecordStore

    rng = np.random.default_rng(0)
    rows = [(ep, step) for ep in ("b", "a", "c") for step in range(int(rng.integers(3, 9)))]
    rows = [rows[i] for i in rng.permutation(len(rows))]
    acts = rng.normal(size=(len(rows), 7)).astype(np.float32)
    states = [None if ep == "c" or (ep, step) == ("a", 1) else [float(step), 1.0, 2.0] for ep, step in rows]
    action_type = pa.list_(pa.float32(), 7)
    table = pa.table(
        {
            "episode_id": [ep for ep, _ in rows],
            "step_id": pa.array([step for _, step in rows], pa.int32()),
            "action": pa.array(acts.tolist(), action_type),
            "state": pa.array(states, pa.list_(pa.float32())),
        }
    )
    store = LakeRecordStore("unused")
    store._add("ds", table)
    store._loaded.add("ds")
    for ep in ("a", "b", "c"):
        mine = sorted((step, i) for i, (e, step) in enumerate(rows) if e == ep)
        np.testing.assert_array_equal(store.actions("ds", ep, 0, 99), acts[[i for _, i in mine]])
        np.testing.assert_array_equal(store.actions("ds", ep, 2, 2), acts[[i for _, i in mine[2:4]]])
    assert store.state("ds", "a", 1) is None and store.state("ds", "c", 0) is None
    np.testing.assert_array_equal(store.state("ds", "b", 2), [2.0, 1.0, 2.0])
    bad = table.set_column(3, "state", pa.array([[1.0, 2.0]] * len(rows), pa.list_(pa.float32())))
    with pytest.raises(RTCacheError, match="2 values, not 3"):
        LakeRecordStore("unused")._add("ds", bad)


def test_snippets_are_cut_at_episode_end_and_mean_is_the_numpy_average(memory_root):
    from runtime.records import LakeRecordStore, choose_actions, snippet

    store = LakeRecordStore(str(memory_root))
    ep = query(memory_root, "SELECT episode_id, n_steps FROM episodes WHERE dataset = 'jaco_play' LIMIT 1").to_pylist()[0]
    acts = np.asarray(
        query(
            memory_root,
            f"""SELECT action FROM steps WHERE dataset = 'jaco_play'
                                             AND episode_id = '{ep["episode_id"]}' ORDER BY step_id""",
        )["action"].to_pylist(),
        dtype=np.float32,
    )
    mid = snippet(store, "jaco_play", ep["episode_id"], 2, 3)
    np.testing.assert_array_equal(mid.actions, acts[2:5])
    assert not mid.short
    end = snippet(store, "jaco_play", ep["episode_id"], ep["n_steps"] - 2, 5)
    assert end.short and len(end.actions) == 2
    s = [snippet(store, "jaco_play", ep["episode_id"], i, 3) for i in (0, 3, 6)]
    np.testing.assert_allclose(
        choose_actions(s, np.array([0.9, 0.5, 0.1]), 3, "mean"), np.mean([x.actions for x in s], axis=0), atol=1e-6
    )
    w = np.array([0.9, 0.5, 0.1])
    np.testing.assert_allclose(
        choose_actions(s, w, 3, "mean", weighted=True),
        np.tensordot(w / w.sum(), np.stack([x.actions for x in s]), axes=1),
        atol=1e-6,
    )
    np.testing.assert_array_equal(choose_actions(s, w, 3, "best"), s[0].actions)


def test_publish_is_idempotent_ids_are_stable_and_verify_catches_a_deleted_point(memory_root, tmp_path, prefect_harness):
    from catalog.versions import current_version
    from flows.publish import publish_flow
    from warehouse.publish import verify
    from warehouse.qdrant import QdrantStore, QdrantTarget, collection_name, point_id

    root = tmp_path / "root"
    shutil.copytree(memory_root, root)
    first = publish_flow(root=str(root))
    publish_flow(root=str(root))
    frames = query(root, "SELECT count(*) AS n FROM embeddings").to_pylist()[0]["n"]
    assert first["qdrant"]["collections"]["pixels"]["points"] == frames
    target = QdrantTarget(path=str(root / "qdrant"))
    store = QdrantStore(target)
    name = collection_name("pixels")
    assert store.count(name) == frames  # twice published, counted once
    assert point_id("a", "b", 1, "c") == point_id("a", "b", 1, "c") != point_id("a", "b", 2, "c")
    store.close()
    v = current_version(root)
    assert verify(str(root), v, target, None)["ok"]
    row = query(root, "SELECT dataset, episode_id, step_id, camera FROM embeddings WHERE dataset = 'bridge' LIMIT 1").to_pylist()[
        0
    ]
    store = QdrantStore(target)
    store.delete(name, [point_id(row["dataset"], row["episode_id"], row["step_id"], row["camera"])])
    store.close()
    report = verify(str(root), v, target, None, sample=10_000)
    assert not report["ok"]
    bad = [c for c in report["checks"] if not c["ok"]]
    assert len(bad) == 1 and bad[0]["dataset"] == "bridge" and bad[0]["store_count"] == bad[0]["lake"] - 1
    publish_flow(root=str(root))  # a re-run completes the publish
    assert verify(str(root), v, target, None)["ok"]


def test_publish_killed_half_way_completes_on_rerun(memory_root, tmp_path, prefect_harness):
    import subprocess
    import sys

    from catalog.versions import current_version
    from warehouse.publish import verify
    from warehouse.qdrant import QdrantStore, QdrantTarget, collection_name

    root = tmp_path / "root"
    shutil.copytree(memory_root, root)
    env = {**os.environ, "PREFECT_API_URL": prefect_harness, "RTCACHE_KILL_AT": "publish:qdrant-batch"}
    cmd = [sys.executable, "-m", "flows.cli", "publish", "--root", str(root), "--json"]
    assert subprocess.run(cmd, env=env, capture_output=True, timeout=300).returncode == -9
    target = QdrantTarget(path=str(root / "qdrant"))
    store = QdrantStore(target)
    partial = store.count(collection_name("pixels"))
    store.close()
    frames = query(root, "SELECT count(*) AS n FROM embeddings").to_pylist()[0]["n"]
    assert 0 < partial < frames
    env.pop("RTCACHE_KILL_AT")
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    pixels = json.loads(done.stdout)["qdrant"]["collections"]["pixels"]  # resumed: only the rest travels
    assert pixels["points"] == frames - partial and pixels["points_already_written"] == partial
    assert verify(str(root), current_version(root), target, None, sample=10_000)["ok"]


def test_filtered_through_qdrant_equals_in_process(memory_root, tmp_path, prefect_harness):
    from flows.publish import publish_flow
    from runtime.memory import Memory
    from warehouse.qdrant import QdrantStore, QdrantTarget, collection_name

    root = tmp_path / "root"
    shutil.copytree(memory_root, root)
    publish_flow(root=str(root))
    mem = Memory.open(str(root), "pixels")
    store = QdrantStore(QdrantTarget(path=str(root / "qdrant")))
    _, vecs = _vectors(root, "WHERE camera = 'front'")
    for q in vecs[[3, 30]]:
        local, _ = mem.search(q, k=10, m=2, mode="filtered", camera="front")
        remote, timing = mem.search(q, k=10, m=2, mode="filtered", camera="front", qdrant=(store, collection_name("pixels")))
        np.testing.assert_allclose([n.score for n in remote], [n.score for n in local], atol=1e-4)
        wider, _ = mem.search(q, k=30, m=2, mode="filtered", camera="front")  # ties may order differently
        assert {(n.dataset, n.episode_id, n.step_id) for n in remote} <= {(n.dataset, n.episode_id, n.step_id) for n in wider}
        assert all(n.camera == "front" for n in remote) and "qdrant_knn" in timing
    store.close()


def test_unreachable_qdrant_is_one_line_naming_the_endpoint(memory_root, tmp_path, prefect_harness, capsys):
    from flows.cli import main as rtcache

    root = tmp_path / "root"
    shutil.copytree(memory_root, root)
    before = sorted(p.name for p in (root / "lake" / "versions").iterdir())
    code = rtcache(["publish", "--root", str(root), "--qdrant-url", "http://127.0.0.1:9"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "Qdrant" in err[0] and "http://127.0.0.1:9 unreachable" in err[0]
    assert sorted(p.name for p in (root / "lake" / "versions").iterdir()) == before  # the lake untouched


def test_search_command_end_to_end(memory_root, tmp_path, capsys):
    import base64
    import json

    from flows.cli import main as rtcache
    from runtime.memory import Memory
    from runtime.records import LakeRecordStore

    # a frame the hierarchical index sampled (15 of the dataset's frames), so a search can find it
    # itself, at least 3 steps before its episode's end (the sample, like the episode ids, depends on
    # the fixture's paths: its first frame was sometimes a last step, whose snippet is short)
    sampled = Memory.open(str(memory_root), "pixels")._local_block("taco_play", "wrist")
    store = LakeRecordStore(str(memory_root))
    episode, step = next(
        (ep, int(st)) for ep, st in zip(sampled.episodes, sampled.steps) if len(store.actions("taco_play", ep, int(st), 3)) == 3
    )
    row = query(
        memory_root,
        "SELECT jpeg FROM frames WHERE dataset = 'taco_play' AND camera = 'wrist' "
        f"AND episode_id = '{episode}' AND step_id = {step}",
    ).to_pylist()[0]
    img = tmp_path / "q.jpg"
    img.write_bytes(row["jpeg"])
    code = rtcache(
        [
            "search",
            "--image",
            str(img),
            "--camera",
            "wrist",
            "--k",
            "5",
            "--m",
            "2",
            "--n",
            "3",
            "--mode",
            "hierarchical",
            "--encoder",
            "pixels",
            "--root",
            str(memory_root),
            "--json",
        ]
    )
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and len(out["neighbours"]) == 5 and len(out["snippet"]) == 3
    assert all(len(a) == 7 for a in out["snippet"]) and {"embed", "centroids", "local_knn", "snippets"} <= set(out["timing_ms"])
    assert set(out["neighbours"][0]) >= {"score", "dataset", "episode_id", "step_id", "camera", "actions"}
    # the query is a taco_play frame: both routers keep its dataset in the top 2 and find the frame itself
    for router in ("centroid", "calibrated"):
        assert (
            rtcache(
                [
                    "search",
                    "--image",
                    str(img),
                    "--camera",
                    "wrist",
                    "--k",
                    "1",
                    "--m",
                    "2",
                    "--router",
                    router,
                    "--encoder",
                    "pixels",
                    "--root",
                    str(memory_root),
                    "--json",
                ]
            )
            == 0
        )
        top = json.loads(capsys.readouterr().out)["neighbours"][0]
        assert top["dataset"] == "taco_play" and top["score"] > 0.99, router
    (tmp_path / "bad.png").write_bytes(b"not an image")
    assert rtcache(["search", "--image", str(tmp_path / "bad.png"), "--encoder", "pixels", "--root", str(memory_root)]) == 2
    assert "not a readable image" in capsys.readouterr().err
    assert rtcache(["search", "--image", str(img), "--encoder", "pixels", "--root", str(tmp_path / "empty")]) == 2
    assert "no such folder (no lake here)" in capsys.readouterr().err
    del base64


def test_mongo_publish_is_idempotent_and_serves_snippets(memory_root, tmp_path, prefect_harness, mongo_uri):
    import uuid

    from catalog.versions import current_version
    from flows.publish import publish_flow
    from runtime.records import LakeRecordStore, MongoRecordStore
    from warehouse.mongo import MongoStore
    from warehouse.publish import verify

    db = f"rtcache_test_{uuid.uuid4().hex[:8]}"
    try:
        publish_flow(root=str(memory_root), mongo_uri=mongo_uri, mongo_db=db)
        publish_flow(root=str(memory_root), mongo_uri=mongo_uri, mongo_db=db)
        steps = query(memory_root, "SELECT count(*) AS n FROM steps").to_pylist()[0]["n"]
        store = MongoStore(mongo_uri, db)
        assert store.count() == steps
        ep = query(memory_root, "SELECT episode_id FROM episodes WHERE dataset = 'bridge' LIMIT 1").to_pylist()[0]["episode_id"]
        np.testing.assert_allclose(
            MongoRecordStore(store).actions("bridge", ep, 1, 3), LakeRecordStore(str(memory_root)).actions("bridge", ep, 1, 3)
        )
        assert verify(str(memory_root), current_version(memory_root), None, (mongo_uri, db, "steps"))["ok"]
    finally:
        import pymongo

        pymongo.MongoClient(mongo_uri).drop_database(db)


def test_mongo_publish_killed_mid_way_completes_on_rerun_and_an_append_reaches_it(
    memory_root, fixtures_dir, tmp_path, prefect_harness, mongo_uri
):
    import uuid

    import pymongo

    from catalog.versions import current_version
    from warehouse.mongo import MongoStore
    from warehouse.publish import verify

    root = tmp_path / "root"
    shutil.copytree(memory_root, root)
    db = f"rtcache_test_{uuid.uuid4().hex[:8]}"
    env = {
        **os.environ,
        "PREFECT_API_URL": prefect_harness,
        "RTCACHE_KILL_AT": "publish:mongo-batch",
        "RTCACHE_MONGO_BATCH": "40",
    }
    cmd = [
        sys.executable,
        "-m",
        "flows.cli",
        "publish",
        "--root",
        str(root),
        "--mongo-uri",
        mongo_uri,
        "--mongo-db",
        db,
        "--json",
    ]
    try:
        assert subprocess.run(cmd, env=env, capture_output=True, timeout=300).returncode == -9
        steps = query(root, "SELECT count(*) AS n FROM steps").to_pylist()[0]["n"]
        store = MongoStore(mongo_uri, db)
        partial = store.count()
        assert 0 < partial < steps
        env.pop("RTCACHE_KILL_AT")
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        assert json.loads(done.stdout)["mongodb"]["documents"] == steps - partial  # resumed from what the store has
        assert store.count() == steps  # no duplicates: the unique index and ids derived from keys
        assert verify(str(root), current_version(root), None, (mongo_uri, db, "steps"))["ok"]
        code, out, err = run_cli(
            [
                "append",
                "--source",
                str(builder(fixtures_dir, "fractal20220817_data")),
                "--root",
                str(root),
                "--mongo-uri",
                mongo_uri,
                "--mongo-db",
                db,
                "--json",
            ]
        )
        assert code == 0, err
        after = query(root, "SELECT count(*) AS n FROM steps").to_pylist()[0]["n"]
        assert after > steps and store.count() == after
        assert verify(str(root), current_version(root), None, (mongo_uri, db, "steps"))["ok"]
        store.close()
    finally:
        pymongo.MongoClient(mongo_uri).drop_database(db)


@pytest.mark.parametrize("kind", ["ivf-rabitq", "hnsw"])
def test_filtered_ann_on_a_large_block_keeps_recall(kind):
    from lake.ann import AnnParams
    from runtime.memory import Block, Memory

    rng = np.random.default_rng(0)
    centers = rng.normal(0, 1, (40, 64)).astype(np.float32)
    big = centers[rng.integers(0, 40, 6000)] + 0.3 * rng.normal(0, 1, (6000, 64)).astype(np.float32)
    small = rng.normal(0, 1, (500, 64)).astype(np.float32) + 3

    def unit(v):
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    blocks = [
        Block("big", "front", [f"e{i // 30}" for i in range(6000)], np.arange(6000) % 30, unit(big)),
        Block("small", "front", [f"e{i // 30}" for i in range(500)], np.arange(500) % 30, unit(small)),
    ]
    mem = Memory.from_blocks("synthetic", blocks, blocks, params=AnnParams(kind=kind))
    assert mem._segments[("big", "front")][0].index is not None and mem._segments[("small", "front")][0].index is None
    queries = unit(centers[rng.integers(0, 40, 20)] + 0.3 * rng.normal(0, 1, (20, 64)).astype(np.float32))
    exact = [
        {(n.dataset, n.episode_id, n.step_id) for n in mem.search(q, k=20, mode="exact", camera="front")[0]} for q in queries
    ]
    brute = Memory.from_blocks("synthetic", blocks, blocks, ann=False)
    for q, want in zip(queries, exact):  # exact mode is exact: the same as a float32 scan
        s = unit(big) @ q
        top = {("big", f"e{i // 30}", int(i % 30)) for i in np.argsort(-s)[:20]}
        assert want == top or len(want & top) >= 19  # float16 storage may swap a near-tie at the border
    got = [
        {(n.dataset, n.episode_id, n.step_id) for n in mem.search(q, k=20, m=2, mode="filtered", camera="front")[0]}
        for q in queries
    ]
    assert np.mean([len(a & b) / 20 for a, b in zip(got, exact)]) >= 0.95
    scanned = [
        {(n.dataset, n.episode_id, n.step_id) for n in brute.search(q, k=20, m=2, mode="filtered", camera="front")[0]}
        for q in queries
    ]
    assert scanned == exact  # without the graph, filtered over both datasets is the exact scan


def test_filtered_skips_a_routed_segment_only_when_its_probe_is_below_the_kth_score(monkeypatch):
    """Two datasets of the same scene both hold neighbours: both are searched in full and the
    result keeps the exact top k's recall; a routed dataset of another scene is probed and skipped."""
    from lake.ann import Segment
    from runtime.memory import Block, Memory

    rng = np.random.default_rng(2)
    dim, rows = 64, 3000

    def unit(v):
        return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)

    centers = rng.normal(0, 1, (20, dim))
    scene = [unit(centers[rng.integers(0, 20, rows)] + 0.3 * rng.normal(0, 1, (rows, dim))) for _ in range(2)]
    other = unit(rng.normal(0, 1, (rows, dim)) + 6 * unit(rng.normal(0, 1, dim)))
    blocks = [
        Block(name, "front", [f"{name}{i // 30}" for i in range(rows)], np.arange(rows) % 30, vectors)
        for name, vectors in (("a", scene[0]), ("b", scene[1]), ("other", other))
    ]
    mem = Memory.from_blocks("synthetic", blocks, blocks)
    owner = {id(seg): ds for (ds, _), segs in mem._segments.items() for seg in segs}
    searched = []
    full_search = Segment.search
    monkeypatch.setattr(Segment, "search", lambda self, q, k: searched.append(owner[id(self)]) or full_search(self, q, k))
    queries = unit(centers[rng.integers(0, 20, 20)] + 0.3 * rng.normal(0, 1, (20, dim)))
    recalls = []
    for q in queries:
        searched.clear()
        got = {(n.dataset, n.episode_id, n.step_id) for n in mem.search(q, k=20, m=3, mode="filtered", camera="front")[0]}
        assert sorted(searched) == ["a", "b"]  # "other" was routed (m=3 of 3) but probed and skipped
        want = {(n.dataset, n.episode_id, n.step_id) for n in mem.search(q, k=20, mode="exact", camera="front")[0]}
        assert {ds for ds, _, _ in want} == {"a", "b"}
        recalls.append(len(got & want) / 20)
    assert np.mean(recalls) >= 0.95


def test_subcentroid_router_keeps_a_tight_dataset_that_the_calibrated_router_drops():
    """The issue's 1M case: a tight dataset (one lab scene) that a query matches well has z about 0
    against its own spread; diffuse datasets (random frames) reach a higher z by noise. Its best
    k-means centre still matches the query far better than any centre of a diffuse dataset."""
    from runtime.memory import Block, Memory

    rng = np.random.default_rng(1)
    dim = 64

    def unit(v):
        return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)

    scene = rng.normal(0, 1, dim)
    tight = unit(scene + 0.5 * rng.normal(0, 1, (300, dim)))
    blocks = [Block("lab", "front", [f"l{i}" for i in range(300)], np.arange(300), tight)]
    for d in range(12):
        blocks.append(
            Block(f"noise{d:02d}", "front", [f"n{i}" for i in range(300)], np.arange(300), unit(rng.normal(0, 1, (300, dim))))
        )
    mem = Memory.from_blocks("synthetic", blocks, blocks)
    queries = unit(scene + 0.5 * rng.normal(0, 1, (30, dim)))

    def hit(router):
        return np.mean(["lab" in mem.top_datasets(q, 3, "front", router) for q in queries])

    assert hit("subcentroid") == 1.0
    assert hit("calibrated") < 0.5


QDRANT_URL = os.environ.get("RTCACHE_TEST_QDRANT_URL")


@pytest.mark.skipif(
    not QDRANT_URL,
    reason="Qdrant server integration: set RTCACHE_TEST_QDRANT_URL (no Qdrant server binary can be installed on our machines)",
)
def test_qdrant_server_publish_verify_and_filtered_search(memory_root, prefect_harness):
    from catalog.versions import current_version
    from flows.publish import publish_flow
    from runtime.memory import Memory
    from warehouse.publish import verify
    from warehouse.qdrant import QdrantStore, QdrantTarget, collection_name

    target = QdrantTarget(url=QDRANT_URL)
    store = QdrantStore(target)
    name = collection_name("pixels")
    if store.client.collection_exists(name):
        store.client.delete_collection(name)
    try:
        publish_flow(root=str(memory_root), qdrant_url=QDRANT_URL)
        publish_flow(root=str(memory_root), qdrant_url=QDRANT_URL)
        assert verify(str(memory_root), current_version(memory_root), target, None)["ok"]
        info = store.client.get_collection(name)
        assert info.config.quantization_config is not None and info.config.hnsw_config.m == 32
        mem = Memory.open(str(memory_root), "pixels")
        _, vecs = _vectors(memory_root, "WHERE camera = 'front'")
        got, _ = mem.search(vecs[0], k=5, m=2, mode="filtered", camera="front", qdrant=(store, name))
        assert got and all(n.camera == "front" for n in got)
    finally:
        store.client.delete_collection(name)
        store.close()


def test_the_image_state_key_reranks_within_the_query_dataset_only():
    """cosine - weight x distance for candidates of the query's dataset; others are charged the pool's
    mean distance, so among themselves they keep their image order."""
    from runtime.memory import Neighbour
    from runtime.search import StateQuery, rank_by_state

    class States:
        positions = {("lab", "a", 0): [0.5, 0.0, 0.8], ("lab", "b", 0): [0.4, 0.0, 0.8], ("lab", "c", 0): None}

        def state(self, dataset, episode_id, step_id):
            found = self.positions.get((dataset, episode_id, step_id))
            return None if found is None else np.asarray(found)

    cands = [
        Neighbour(0.99, "lab", "a", 0, "side"),
        Neighbour(0.98, "lab", "b", 0, "side"),
        Neighbour(0.97, "other", "x", 0, "side"),
        Neighbour(0.96, "lab", "c", 0, "side"),
        Neighbour(0.95, "other", "y", 0, "side"),
    ]
    query = StateQuery(np.array([0.4, 0.0, 0.8], np.float32), "lab")
    ranked = rank_by_state(cands, States(), query, weight=1.0)
    assert [r.neighbour.episode_id for r in ranked] == ["b", "x", "c", "y", "a"]
    by_id = {r.neighbour.episode_id: r for r in ranked}
    assert by_id["a"].state_distance_m == pytest.approx(0.1, abs=1e-6) and by_id["b"].state_distance_m == pytest.approx(
        0.0, abs=1e-6
    )
    assert by_id["x"].state_distance_m is None and by_id["x"].key_score == pytest.approx(0.97 - 0.05, abs=1e-6)
    assert [r.neighbour.episode_id for r in rank_by_state(cands, States(), query, weight=0.0)] == ["a", "b", "x", "c", "y"]


def test_search_refuses_the_state_key_without_a_state(memory_root, tmp_path):
    from conftest import run_cli

    from catalog.duck import query

    jpeg = query(memory_root, "SELECT jpeg FROM frames LIMIT 1").to_pylist()[0]["jpeg"]
    img = tmp_path / "q.jpg"
    img.write_bytes(jpeg)
    code, _, err = run_cli(
        ["search", "--image", str(img), "--encoder", "pixels", "--key", "image+state", "--root", str(memory_root)]
    )
    assert code != 0 and "--state x,y,z --state-dataset" in err
    code, _, err = run_cli(
        [
            "search",
            "--image",
            str(img),
            "--encoder",
            "pixels",
            "--key",
            "image+state",
            "--state",
            "1,2",
            "--state-dataset",
            "bridge",
            "--root",
            str(memory_root),
        ]
    )
    assert code != 0 and "--state: not 3 finite" in err


def test_one_source_frame_one_vector_and_a_top_50_of_distinct_images(memory_root):
    """Issue 26: frames stored = embeddings = indexed rows per dataset, fewer than the steps that show
    them for a low-rate source (bridge, 5 Hz), and a query's top 50 holds 50 distinct images."""
    from catalog.versions import current_version
    from runtime.memory import Memory

    version = current_version(memory_root)
    counts = {
        r["dataset"]: r
        for r in query(
            memory_root,
            """SELECT f.dataset, count(*) AS frames, (SELECT count(*) FROM embeddings e WHERE e.dataset = f.dataset) AS embedded,
                      (SELECT count(*) FROM steps s WHERE s.dataset = f.dataset) * count(DISTINCT f.camera) AS shown
               FROM frames f WHERE NOT f.dummy GROUP BY f.dataset""",
        ).to_pylist()
    }
    ann = version.artifacts.ann["pixels"]
    for ds, r in counts.items():
        assert r["frames"] == r["embedded"] == sum(int(s["rows"]) for s in ann.segments(ds)), ds
    assert counts["bridge"]["frames"] * 2 <= counts["bridge"]["shown"]  # 5 Hz: each frame shown on 2 steps
    mem = Memory.open(str(memory_root), "pixels")
    row = query(memory_root, "SELECT vector FROM embeddings WHERE dataset = 'bridge' AND camera = 'front' LIMIT 1")
    q = np.asarray(row.to_pylist()[0]["vector"], np.float32)
    hits, _ = mem.search(q, k=50, mode="exact", camera="front")
    keys = ", ".join(f"('{n.dataset}', '{n.episode_id}', {n.step_id})" for n in hits)
    images = query(
        memory_root,
        f"""SELECT md5(f.jpeg) AS h FROM frames f JOIN (VALUES {keys}) v(dataset, episode_id, step_id)
            USING (dataset, episode_id, step_id) WHERE f.camera = 'front'""",
    ).to_pylist()
    assert len(hits) == 50 and len(images) == 50 and len({r["h"] for r in images}) == 50
