"""The compact ANN segments (lake/ann.py, issue 26) on a real lake: the index stage writes one
faiss IVF-RaBitQ file per large (dataset, camera) segment, checksummed in the manifest; a fresh
Memory reads it and keeps the exact top k's recall; damage to it is found by `verify --lake`; the
HNSW kind stays an option and an artifact written before `kind` existed reads as HNSW."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # bench/_lake.py: the synthetic lake writer

DIM = 96


def _unit(v):
    return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)


def _scene(rng, rows):
    centres = rng.normal(0, 1, (30, DIM))
    return centres, _unit(centres[rng.integers(0, 30, rows)] + 0.35 * rng.normal(0, 1, (rows, DIM)))


@pytest.fixture
def indexed(tmp_path, prefect_harness):
    from bench._lake import ENCODER, commit_synthetic_lake
    from flows.index import index_flow

    rng = np.random.default_rng(3)
    centres, big = _scene(rng, 5000)
    _, small = _scene(rng, 400)
    root = tmp_path / "root"
    commit_synthetic_lake(str(root), [("big", big), ("small", small)], seed=3)
    index_flow(root=str(root), encoder=ENCODER, sample_size=300, seed=0)
    return root, centres, rng


def test_the_index_stage_writes_checksummed_ivf_segments_that_a_fresh_memory_searches(indexed):
    from bench._lake import ENCODER
    from catalog.versions import current_version
    from runtime.memory import Memory

    root, centres, rng = indexed
    version = current_version(root)
    ann = version.artifacts.ann[ENCODER]
    assert ann.params["kind"] == "ivf-rabitq"
    big = ann.datasets["big"]["front"][0]
    assert "ivf" in big and "index" not in big and "ivf" not in ann.datasets["small"]["front"][0]  # small: scanned
    listed = {e.path: e for e in version.artifact_files}
    assert listed[big["ivf"]].sha256 and listed[big["ivf"]].bytes == (root / "lake" / big["ivf"]).stat().st_size
    mem = Memory(str(root), ENCODER)
    queries = _unit(centres[rng.integers(0, 30, 20)] + 0.35 * rng.normal(0, 1, (20, DIM)))
    recalls = []
    for q in queries:
        got = {(n.episode_id, n.step_id) for n in mem.search(q, k=20, m=2, mode="filtered", camera="front")[0]}
        want = {(n.episode_id, n.step_id) for n in mem.search(q, k=20, mode="exact", camera="front")[0]}
        recalls.append(len(got & want) / 20)
    assert np.mean(recalls) >= 0.95
    seg = mem._segments[("big", "front")][0]
    assert seg.params.kind == "ivf-rabitq" and seg.index.ntotal == 5000


def test_damage_to_an_ivf_file_is_found_by_verify(indexed):
    from bench._lake import ENCODER
    from catalog.versions import current_version

    root, _, _ = indexed
    path = root / "lake" / current_version(root).artifacts.ann[ENCODER].datasets["big"]["front"][0]["ivf"]
    assert run_cli(["verify", "--lake", "--root", str(root), "--json"])[0] == 0
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    code, out, _ = run_cli(["verify", "--lake", "--root", str(root), "--json"])
    assert code == 1 and path.name in json.dumps(json.loads(out))


def test_an_artifact_recorded_before_kinds_existed_reads_as_hnsw():
    from lake.ann import AnnParams

    old = {"connectivity": 32, "expansion_add": 128, "expansion_search": 64, "probe_expansion": 16, "min_rows": 2048}
    assert AnnParams.from_record(old).kind == "hnsw"
    assert AnnParams.from_record(old).key().startswith("usearch-hnsw")
    assert AnnParams.from_record({**old, "kind": "ivf-rabitq"}).key() == AnnParams().key()
    with pytest.raises(ValueError, match="unknown ANN kind"):
        from lake.ann import Segment

        Segment(np.zeros((1, 4), np.float16), AnnParams(kind="lsh"))


def test_the_hnsw_kind_stays_an_option_and_a_default_index_replaces_it(indexed):
    from bench._lake import ENCODER
    from catalog.versions import current_version
    from runtime.memory import Memory

    root, centres, rng = indexed
    code, out, err = run_cli(
        ["index", "--root", str(root), "--encoder", ENCODER, "--sample-size", "300", "--ann-kind", "hnsw", "--json"]
    )
    assert code == 0, err
    big = current_version(root).artifacts.ann[ENCODER].datasets["big"]["front"][0]
    assert "index" in big and "ivf" not in big and big["index"].endswith(".usearch")
    mem = Memory(str(root), ENCODER)
    q = _unit(centres[0] + 0.35 * rng.normal(0, 1, DIM))
    hnsw = {(n.episode_id, n.step_id) for n in mem.search(q, k=20, m=2, mode="filtered", camera="front")[0]}
    want = {(n.episode_id, n.step_id) for n in mem.search(q, k=20, mode="exact", camera="front")[0]}
    assert mem._segments[("big", "front")][0].params.kind == "hnsw" and len(hnsw & want) >= 18
    code, out, err = run_cli(["index", "--root", str(root), "--encoder", ENCODER, "--sample-size", "300", "--json"])
    assert code == 0 and json.loads(out)["created"], err  # another kind: not up to date, rebuilt
    assert "ivf" in current_version(root).artifacts.ann[ENCODER].datasets["big"]["front"][0]


def test_every_segment_carries_its_confidence_calibration_and_an_index_without_it_is_rebuilt(indexed):
    """The index stage writes each segment's held-out best scores (`.calib.npy`, checksummed); a
    version indexed before they existed is not up to date, so `rtcache index` rebuilds it."""
    from dataclasses import replace

    import pyarrow.parquet as pq

    from bench._lake import ENCODER
    from catalog.versions import current_version
    from flows.index import index_up_to_date
    from lake.ann import AnnParams, calibration_scores, segment_rows
    from transforms.tasks import IndexParams

    root, _, _ = indexed
    version = current_version(root)
    ann = version.artifacts.ann[ENCODER]
    listed = {e.path: e for e in version.artifact_files}
    for ds in ("big", "small"):
        seg = ann.datasets[ds]["front"][0]
        stored = np.load(root / "lake" / seg["calibration"])
        assert listed[seg["calibration"]].sha256 and len(stored) == min(AnnParams().calibration_queries, seg["rows"])
        ids = pq.read_table(root / "lake" / seg["ids"]).column("episode_id").to_pylist()
        vectors = np.asarray(segment_rows(root / "lake", seg))
        np.testing.assert_array_equal(stored, calibration_scores(vectors, ids, AnnParams().calibration_queries, 0))
    params = IndexParams(encoder=ENCODER, sample_size=300, sampling="random", seed=0)
    assert index_up_to_date(version, params)
    old = {
        ds: {cam: [{k: v for k, v in s.items() if k != "calibration"} for s in segs] for cam, segs in cams.items()}
        for ds, cams in ann.datasets.items()
    }
    stale = replace(version, artifacts=version.artifacts.with_ann(ENCODER, replace(ann, datasets=old)))
    assert not index_up_to_date(stale, params)


def test_segments_index_in_the_fast_scan_layout_and_a_plain_layout_index_still_searches():
    import faiss

    from lake.ann import AnnParams, Segment, one_faiss_thread

    rng = np.random.default_rng(3)
    centers = rng.normal(0, 1, (30, 96)).astype(np.float32)
    rows = centers[rng.integers(0, 30, 5000)] + 0.4 * rng.normal(0, 1, (5000, 96)).astype(np.float32)
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    ids = ([f"e{i // 25}" for i in range(5000)], np.arange(5000) % 25)
    fast = Segment.in_memory(rows, *ids, params=AnnParams())
    assert isinstance(fast.index, faiss.IndexIVFRaBitQFastScan)
    plain_index = faiss.IndexIVFRaBitQ(faiss.IndexFlatIP(96), 96, AnnParams().lists(5000), faiss.METRIC_INNER_PRODUCT, True, 1)
    plain_index.train(rows)
    plain_index.add(rows)
    plain = Segment(np.asarray(rows, np.float16), AnnParams(), ids=ids, index=plain_index)
    queries = rows[rng.choice(5000, 20, replace=False)] + 0.05 * rng.normal(0, 1, (20, 96)).astype(np.float32)
    for seg in (fast, plain):
        recall = [
            len(set(seg.search(q, 20)[1].tolist()) & set(seg.exact(q, 20)[1].tolist())) / 20
            for q in queries / np.linalg.norm(queries, axis=1, keepdims=True)
        ]
        assert np.mean(recall) >= 0.9
    before = faiss.omp_get_max_threads()
    with one_faiss_thread():
        assert faiss.omp_get_max_threads() == 1
    assert faiss.omp_get_max_threads() == before
