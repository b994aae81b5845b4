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
    mem = Memory.open(str(root), ENCODER)
    queries = _unit(centres[rng.integers(0, 30, 20)] + 0.35 * rng.normal(0, 1, (20, DIM)))
    recalls = []
    for q in queries:
        got = {(n.episode_id, n.step_id) for n in mem.search(q, k=20, m=2, mode="filtered", camera="front")[0]}
        want = {(n.episode_id, n.step_id) for n in mem.search(q, k=20, mode="exact", camera="front")[0]}
        recalls.append(len(got & want) / 20)
    assert np.mean(recalls) >= 0.95
    seg = mem._segments[("big", "front")][0]
    assert seg.params.kind == "ivf-rabitq" and seg.index.ntotal == 5000
    fresh = Memory.open(str(root), ENCODER)._all_segments()[("big", "front")][0]
    assert fresh._ids is None and fresh.index is not None and fresh._ids is not None  # read with the index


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
    mem = Memory.open(str(root), ENCODER)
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

    from lake.ann import FASTSCAN_IMPLEM, AnnParams, Segment

    rng = np.random.default_rng(3)
    centers = rng.normal(0, 1, (30, 96)).astype(np.float32)
    rows = centers[rng.integers(0, 30, 5000)] + 0.4 * rng.normal(0, 1, (5000, 96)).astype(np.float32)
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    ids = ([f"e{i // 25}" for i in range(5000)], np.arange(5000) % 25)
    fast = Segment.in_memory(rows, *ids, params=AnnParams())
    assert isinstance(fast.index, faiss.IndexIVFRaBitQFastScan) and fast.index.implem == FASTSCAN_IMPLEM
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


def test_the_coarse_step_picks_the_lists_and_centre_scores_faiss_own_quantizer_picks():
    """The int8 shortlist + exact float32 rescoring (lake/ann.py Coarse) against faiss's flat
    quantizer: the same lists in the same order with the same inner products, so the candidates of
    a search through it equal faiss's own search's."""
    import faiss

    from lake.ann import AnnParams, Coarse, Segment

    rng = np.random.default_rng(5)
    rows = _unit(rng.normal(0, 1, (40, 96))[rng.integers(0, 40, 6000)] + 0.5 * rng.normal(0, 1, (6000, 96)))
    seg = Segment.in_memory(rows, [f"e{i // 50}" for i in range(6000)], np.arange(6000) % 50, params=AnnParams())
    coarse = Coarse.of(seg.index)
    for q in _unit(rng.normal(0, 1, (25, 96))):
        for nprobe in (1, 4, 32, seg.index.nlist + 5):
            lists, dis = coarse.nearest(q, nprobe)
            want_d, want_l = seg.index.quantizer.search(q[None], min(nprobe, seg.index.nlist))
            assert lists.tolist() == want_l[0].tolist()
            np.testing.assert_allclose(dis, want_d[0], atol=1e-6)
        params = faiss.IVFSearchParameters()
        params.nprobe = 32
        _, want = seg.index.search(q[None], 300, params=params)
        assert set(seg._candidates(q, 300, 32)[0].tolist()) == set(want[0][want[0] >= 0].tolist())


def test_a_query_is_made_once_in_every_form_a_segment_reads():
    """Query.of (runtime/memory.py makes one per search and passes it to every segment it touches):
    its float16 form is the vector's own conversion, its hi/lo halves add back up to the float32
    vector, its int8 form peaks at 127, and a Query passed again is the same object."""
    from lake.ann import LO_SCALE, Query

    rng = np.random.default_rng(12)
    for q in _unit(rng.normal(0, 1, (8, 2176))).astype(np.float32):
        q[:3] = [1e-9, -3e-5, 0.0]  # below float16's normal range
        made = Query.of(q)
        assert Query.of(made) is made and made.vector.tolist() == q.tolist()
        assert made.f16.tolist() == q.astype(np.float16).tolist()
        halves = made.hi[0].astype(np.float64) + made.lo[0].astype(np.float64) / LO_SCALE
        assert np.max(np.abs(halves - q)) < 1e-7  # ~22 of float32's 24 bits
        assert made.int8.dtype == np.int8 and int(np.abs(made.int8).max()) == 127
        assert np.max(np.abs(made.int8[0] * (np.abs(q).max() / 127.0) - q)) <= np.abs(q).max() / 254.0 + 1e-7


def test_scores_match_float64_arithmetic_on_the_stored_float16_rows():
    """_scores: numkong's float16 dot products with the query split in two halves (hi + lo scaled
    out of float16's subnormals) stay as close to exact as a float32 computation."""
    from lake.ann import _scores

    rng = np.random.default_rng(8)
    stored = _unit(rng.normal(0, 1, (300, 2176))).astype(np.float16)
    q = _unit(rng.normal(0, 1, 2176) + 0.8 * stored[0].astype(np.float64))
    q[:4] = [0.0, 1e-9, -3e-5, 1e-6]  # components below float16's normal range
    exact = stored.astype(np.float64) @ q.astype(np.float64) / np.linalg.norm(stored.astype(np.float64), axis=1)
    got = _scores(stored, q)
    assert got.dtype == np.float32 and got.shape == (300,)
    assert np.max(np.abs(got - exact)) < 1e-6
    assert _scores(np.zeros((0, 2176), np.float16), q).shape == (0,)


def test_numpy_blas_runs_on_one_thread_while_a_search_holds_it_and_nested_holders_do_not_restore_early():
    from threadpoolctl import ThreadpoolController

    from lake.ann import AnnParams, Segment
    from lake.threads import one_blas_thread

    def blas_threads():  # numpy's own OpenBLAS (loaded before the limit's controller, as it always is)
        return [i["num_threads"] for i in ThreadpoolController().info() if i["user_api"] == "blas" and "numpy" in i["filepath"]]

    before = blas_threads()
    assert before
    seen = []
    rows = _unit(np.random.default_rng(2).normal(0, 1, (3000, 96)))
    seg = Segment.in_memory(rows, [f"e{i // 30}" for i in range(3000)], np.arange(3000) % 30, params=AnnParams())
    original = seg._candidates

    def watched(*args):
        seen.append(blas_threads())
        return original(*args)

    seg._candidates = watched
    with one_blas_thread():
        seg.search(rows[0], 10)  # a nested holder inside
        assert set(blas_threads()) == {1}
    seg.search(rows[1], 10)
    assert seen and all(set(s) == {1} for s in seen)
    assert blas_threads() == before


def test_a_memory_splits_a_querys_scans_over_threads_only_right_after_its_last_query(monkeypatch):
    """A scan splits its lists over faiss's OpenMP threads (faiss's own
    count) only when the memory's previous query ended less than SPLIT_WITHIN_S ago, while those
    threads still spin, and its warmer is not reading (the second core is the warmer's); after a
    pause every scan of the query runs on the calling thread (waking a sleeping thread cost ~10 ms
    a query here). The caller's own count is restored, and libgomp keeps
    it per thread, so another thread's is never touched."""
    import contextlib
    import threading
    import types

    import faiss

    import lake.ann as ann_module
    import runtime.memory as memory_module
    from lake.ann import SPLIT_WITHIN_S
    from lake.threads import omp_threads
    from runtime.memory import Block, Memory

    rng = np.random.default_rng(3)
    blocks = [
        Block(ds, "front", [f"e{i // 30}" for i in range(3000)], np.arange(3000) % 30, _unit(rng.normal(0, 1, (3000, 96))))
        for ds in ("a", "b")
    ]
    mem = Memory.from_blocks("synthetic", blocks, blocks)
    real, seen, clock = ann_module.omp_threads, [], [100.0]

    @contextlib.contextmanager
    def watched(n):
        with real(n):
            seen.append(faiss.omp_get_max_threads())
            yield

    monkeypatch.setattr(ann_module, "omp_threads", watched)
    monkeypatch.setattr(memory_module, "time", types.SimpleNamespace(monotonic=lambda: clock[0], perf_counter=lambda: 0.0))
    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(2)
    try:
        q = blocks[0].vectors[0]
        mem.search(q, k=10, m=2, mode="filtered", camera="front")  # the first query: nothing awake
        first, seen[:] = list(seen), []
        clock[0] += SPLIT_WITHIN_S / 2
        mem.search(q, k=10, m=2, mode="filtered", camera="front")  # right after it
        soon, seen[:] = list(seen), []
        clock[0] += 0.1  # a robot's 10 Hz
        mem.search(q, k=10, m=2, mode="filtered", camera="front")
        later, seen[:] = list(seen), []
        mem.warmer = types.SimpleNamespace(finished=False)  # a warmer still reading: the second core is its
        mem.search(q, k=10, m=2, mode="filtered", camera="front")
        clock[0] += SPLIT_WITHIN_S / 2
        mem.search(q, k=10, m=2, mode="filtered", camera="front")  # right after the last: still one thread
        warming, seen[:] = list(seen), []
        mem.warmer.finished = True
        clock[0] += SPLIT_WITHIN_S / 2
        mem.search(q, k=10, m=2, mode="filtered", camera="front")
        warmed = list(seen)
        assert faiss.omp_get_max_threads() == 2  # the caller's count, restored
    finally:
        faiss.omp_set_num_threads(before)
    assert first and set(first) == {1} and soon and set(soon) == {2} and later and set(later) == {1}
    assert warming and set(warming) == {1} and warmed and set(warmed) == {2}

    other = []
    with omp_threads(1):
        worker = threading.Thread(target=lambda: other.append(faiss.omp_get_max_threads()))
        worker.start()
        worker.join()
        assert faiss.omp_get_max_threads() == 1
    assert other == [before] and faiss.omp_get_max_threads() == before


def test_a_recorded_index_is_searched_with_the_codes_search_params_and_keeps_its_build_params():
    """Search-only fields (nprobe, rescore, the probe's, ef) are the code's for any recorded index,
    so a lake indexed before a search default changed is searched as a new one and not rebuilt for
    it; a build field recorded differently still differs (and `rtcache index` rebuilds for it)."""
    from dataclasses import asdict

    from lake.ann import SEARCH_FIELDS, AnnParams

    old_search = {**asdict(AnnParams()), "nprobe": 4, "probe_nprobe": 4, "probe_candidates": 10, "rescore": 100}
    assert AnnParams.from_record(old_search) == AnnParams()
    assert AnnParams.from_record({**asdict(AnnParams()), "lists_per_sqrt": 2.0}) != AnnParams()
    assert set(SEARCH_FIELDS) <= set(asdict(AnnParams()))


def test_a_large_segment_rescores_more_candidates_and_a_small_one_the_floor(monkeypatch):
    """1-bit codes rank a bigger segment's near-ties worse (10M bench: recall@50 0.872 at 320
    rescored in a 1.58M-row segment, 0.958 at 640), so the rescoring depth grows with sqrt(rows)
    above the floor; the search asks the IVF for exactly that many."""
    from lake.ann import AnnParams, Segment

    p = AnnParams()
    assert (p.rescored(5000, 50), p.rescored(474_000, 50), p.rescored(1_580_000, 50)) == (320, 344, 628)
    assert p.rescored(5000, 500) == 500  # never fewer than k
    rng = np.random.default_rng(0)
    vecs = _unit(rng.normal(0, 1, (4096, DIM)))
    seg = Segment.in_memory(vecs, ["e"] * 4096, np.arange(4096), AnnParams(min_rows=1000, rescore_per_sqrt=8.0))
    asked = []
    found = seg._candidates
    monkeypatch.setattr(seg, "_candidates", lambda q, n, nprobe: asked.append(n) or found(q, n, nprobe))
    scores, rows = seg.search(vecs[3], 10)
    assert asked == [512] and rows[np.argmax(scores)] == 3  # 8 x sqrt(4096)


def test_each_segment_scans_the_fewest_lists_that_keep_its_held_out_recall(tmp_path):
    """The index stage tunes each IVF's nprobe on held-out frames searched as new episodes' (their own
    episode left out): the fewest lists within `tune_loss` of nprobe's recall, stored in the .ivf
    (faiss keeps nprobe) and read back by a fresh segment; a segment where only nprobe lists keep
    it stores no choice and scans `nprobe`. The held-out pass's top k is the brute-force one, and
    the chosen count keeps that recall through the runtime's own search path."""
    from dataclasses import replace

    from lake.ann import NPROBE_STEPS, AnnParams, Query, Segment, held_out, write_segment

    rng = np.random.default_rng(5)
    _, rows = _scene(rng, 6000)
    rows16 = rows.astype(np.float16)
    eps, steps = [f"e{i // 25:04d}" for i in range(6000)], np.arange(6000) % 25
    held = held_out(rows16, eps, 256, 0, 50)
    stored = _unit(rows16.astype(np.float32))
    codes = np.arange(6000) // 25
    for row, top in zip(held.tuned, held.top):
        scores = stored @ stored[row]
        scores[codes == codes[row]] = -np.inf
        assert set(top.tolist()) == set(np.argsort(-scores)[:50].tolist())
    assert len(held.tuned) == 128 and set(held.tuned) <= set(held.picked)

    params = AnnParams()
    rec = write_segment(tmp_path, "seg", rows16, eps, steps, params)
    seg = Segment.open(tmp_path, rec, params)
    chosen = seg.index.nprobe
    assert chosen in NPROBE_STEPS and chosen < params.nprobe and seg.nprobe == chosen
    assert Segment.open(tmp_path, rec, replace(params, nprobe_tuned=False)).nprobe == params.nprobe
    assert Segment.open(tmp_path, rec, replace(params, nprobe=4)).nprobe == 4  # never more than asked

    def held_out_recall(segment):  # through the runtime's own coarse step, candidates and rescoring
        n, hits = params.rescored(6000, 50), 0
        for row, top in zip(held.tuned, held.top):
            q = Query.of(stored[row])
            found = segment._candidates(q, n + 25, segment.nprobe)[0]
            scores, kept = segment._rescore(q, np.sort(found[codes[found] != codes[row]][:n]))
            hits += len(set(kept[np.argsort(-scores)[:50]].tolist()) & set(top.tolist()))
        return hits / held.top.size

    full = Segment.open(tmp_path, rec, replace(params, nprobe_tuned=False))
    assert held_out_recall(seg) >= held_out_recall(full) - params.tune_loss - 0.01 > 0.9

    never = replace(params, tune_loss=-1.0)  # no fewer lists can gain recall: no choice is stored
    rec = write_segment(tmp_path, "never", rows16, eps, steps, never)
    seg = Segment.open(tmp_path, rec, never)
    assert seg.index.nprobe == 1 and seg.nprobe == params.nprobe  # faiss's default: no choice stored
    one = held_out(rows16, ["e"] * 6000, 256, 0, 50)
    assert len(one.picked) == 0 and len(one.top) == 0  # one episode: nothing held out, nothing tuned
