"""One copy of each vector (lake/vectors.py, issue 26): the embeddings Parquet is written so that its
vector pages read in place, the ANN segments and sample sidecars name those pages instead of
copying them, and a file laid out otherwise (an older lake's) still works through a copy."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # bench/_lake.py: the synthetic lake writer

DIM = 64


def _embeddings(rows: int, cameras=("front",), seed: int = 0, interleave: bool = False):
    from schemas.lake import EMBEDDINGS

    rng = np.random.default_rng(seed)
    vec = rng.normal(0, 1, (rows, DIM)).astype(np.float16)
    n_cam = len(cameras)
    cams = [cameras[i % n_cam] for i in range(rows)] if interleave else [cameras[i * n_cam // rows] for i in range(rows)]
    table = pa.table(
        {
            "dataset": ["d"] * rows,
            "episode_id": [f"e{i // 50:05d}" for i in range(rows)],
            "step_id": pa.array([i % 50 for i in range(rows)], pa.int32()),
            "camera": cams,
            "encoder": ["x"] * rows,
            "vector": pa.ListArray.from_arrays(
                pa.array(np.arange(0, rows * DIM + 1, DIM, dtype=np.int32)), pa.array(vec.reshape(-1))
            ),
        },
        schema=EMBEDDINGS,
    )
    return table, vec


def test_an_embeddings_file_reads_in_place_row_for_row(tmp_path):
    from lake.files import write_table_file
    from lake.vectors import ROW_GROUP_ROWS, MappedRows, file_runs, map_runs

    table, vec = _embeddings(2 * ROW_GROUP_ROWS + 777)
    write_table_file(tmp_path / "e.parquet", "embeddings", table)
    dim, runs = file_runs(tmp_path / "e.parquet", "e.parquet")
    assert dim == DIM and [first for first, _ in runs] == [0, ROW_GROUP_ROWS, 2 * ROW_GROUP_ROWS]
    rows = map_runs(tmp_path, [r for _, r in runs], dim)
    assert isinstance(rows, MappedRows) and rows.shape == vec.shape
    np.testing.assert_array_equal(np.asarray(rows), vec)
    pick = np.array([0, 5, ROW_GROUP_ROWS - 1, ROW_GROUP_ROWS, 2 * ROW_GROUP_ROWS + 776, 3])  # across parts, any order
    np.testing.assert_array_equal(rows[pick], vec[pick])
    again = np.array([ROW_GROUP_ROWS + 1, 2, ROW_GROUP_ROWS + 1, 2 * ROW_GROUP_ROWS])  # repeats, unsorted
    np.testing.assert_array_equal(rows[again], vec[again])
    assert rows[np.zeros(0, np.int64)].shape == (0, DIM)
    for outside in (len(vec), -1):  # never a row of another part, never a silent short answer
        with pytest.raises(IndexError):
            rows[np.array([3, outside])]
    np.testing.assert_array_equal(rows[ROW_GROUP_ROWS - 10 : ROW_GROUP_ROWS + 10], vec[ROW_GROUP_ROWS - 10 : ROW_GROUP_ROWS + 10])
    assert pq.read_table(tmp_path / "e.parquet").equals(table)  # still an ordinary Parquet file to every reader


def test_a_file_in_the_default_layout_is_not_read_in_place_and_its_segment_keeps_a_copy(tmp_path):
    from lake.ann import AnnParams, segment_rows, write_dataset_segments
    from lake.vectors import file_runs

    table, vec = _embeddings(12000)  # 1.5 MB of vectors: two pages in one row group
    rel = "data/embeddings/dataset=d/part-old.parquet"
    (tmp_path / rel).parent.mkdir(parents=True)
    pq.write_table(table, tmp_path / rel, compression="none", use_dictionary=False)  # 1 MB pages: an older lake's
    assert file_runs(tmp_path / rel, rel) is None
    segs = write_dataset_segments(tmp_path, "x", "d", [rel], "t", AnnParams())
    seg = segs["front"][0]
    assert "vectors" in seg and "runs" not in seg
    np.testing.assert_array_equal(np.asarray(segment_rows(tmp_path, seg)), vec)


def test_interleaved_cameras_are_not_mapped_and_contiguous_ones_are(tmp_path):
    from lake.ann import AnnParams, mapped_blocks, segment_rows, write_dataset_segments
    from lake.files import write_table_file

    table, vec = _embeddings(3000, cameras=("front", "wrist"), interleave=True)
    write_table_file(tmp_path / "i.parquet", "embeddings", table)
    assert mapped_blocks(tmp_path, ["i.parquet"]) is None
    table, vec = _embeddings(3000, cameras=("front", "wrist"))
    write_table_file(tmp_path / "c.parquet", "embeddings", table)
    segs = write_dataset_segments(tmp_path, "x", "d", ["c.parquet"], "t", AnnParams(min_rows=1000))
    for cam, half in (("front", vec[:1500]), ("wrist", vec[1500:])):
        seg = segs[cam][0]
        assert "runs" in seg and "vectors" not in seg and "ivf" in seg
        np.testing.assert_array_equal(np.asarray(segment_rows(tmp_path, seg)), half)


def test_a_writer_whose_pages_do_not_read_back_fails_loudly(tmp_path):
    from lake.vectors import check_written

    table, _ = _embeddings(12000)
    pq.write_table(table, tmp_path / "d.parquet", compression="none", use_dictionary=False)  # 1 MB pages
    with pytest.raises(RuntimeError, match="one page a row group"):
        check_written(tmp_path / "d.parquet", table.column("vector"))
    from lake.files import write_table_file

    write_table_file(tmp_path / "ok.parquet", "embeddings", table)  # laid out in place, other rows expected
    other, _ = _embeddings(12000, seed=1)
    with pytest.raises(RuntimeError, match="do not read back"):
        check_written(tmp_path / "ok.parquet", other.column("vector"))


def test_a_segment_over_many_files_searches_like_one_array(tmp_path, prefect_harness, monkeypatch):
    """The index stage over a dataset whose embeddings span several files: its segment is several
    runs, mapped in place; exact search equals a numpy scan of the vectors, filtered keeps recall."""
    import bench._lake as synthetic
    from catalog.versions import current_version
    from flows.index import index_flow
    from lake.vectors import MappedRows
    from runtime.memory import Memory

    monkeypatch.setattr(synthetic, "ROWS_PER_FILE", 1500)
    rng = np.random.default_rng(4)
    centres = rng.normal(0, 1, (20, DIM))
    big = centres[rng.integers(0, 20, 5000)] + 0.35 * rng.normal(0, 1, (5000, DIM))
    big = (big / np.linalg.norm(big, axis=1, keepdims=True)).astype(np.float32)
    root = tmp_path / "root"
    synthetic.commit_synthetic_lake(str(root), [("big", big)], seed=4)
    index_flow(root=str(root), encoder=synthetic.ENCODER, sample_size=300, seed=0)
    seg_rec = current_version(root).artifacts.ann[synthetic.ENCODER].datasets["big"]["front"][0]
    assert "runs" in seg_rec and not list((root / "lake").rglob("*.f16.npy"))
    mem = Memory.open(str(root), synthetic.ENCODER)
    seg = mem._all_segments()[("big", "front")][0]
    assert isinstance(seg.vectors, MappedRows) and len(seg.vectors.parts) == 4
    stored = big.astype(np.float16).astype(np.float32)
    stored /= np.linalg.norm(stored, axis=1, keepdims=True)
    recalls = []
    for q in big[rng.choice(5000, 10, replace=False)] + 0.05 * rng.normal(0, 1, (10, DIM)).astype(np.float32):
        q = (q / np.linalg.norm(q)).astype(np.float32)
        scores = stored @ q
        want = set(np.argsort(-scores, kind="stable")[:20].tolist())  # the segment's rows are the files' order
        got_scores, got_rows = seg.exact(q, 20)
        np.testing.assert_allclose(got_scores, scores[got_rows], atol=1e-5)  # row r is vector r
        np.testing.assert_allclose(np.sort(got_scores), np.sort(scores[list(want)]), atol=2e-3)  # f16 scan ties aside
        eps, steps = seg.ids()
        filtered = {(n.episode_id, n.step_id) for n in mem.search(q, k=20, m=1, mode="filtered", camera="front")[0]}
        recalls.append(len(filtered & {(eps[r], int(steps[r])) for r in want}) / 20)
    assert np.mean(recalls) >= 0.95


def test_verify_counts_runs_that_name_bytes_outside_the_versions_embeddings(tmp_path):
    from catalog.invariants import _runs_outside
    from lake.ann import AnnParams, write_dataset_segments
    from lake.files import FileEntry, write_table_file

    table, _ = _embeddings(3000)
    size, digest = write_table_file(tmp_path / "e.parquet", "embeddings", table)
    seg = write_dataset_segments(tmp_path, "x", "d", ["e.parquet"], "t", AnnParams())["front"][0]
    entry = FileEntry("embeddings", "d", "e.parquet", 3000, size, digest)
    assert _runs_outside(tmp_path, seg, {"e.parquet": entry}) == 0
    assert _runs_outside(tmp_path, seg, {}) == 1  # the file is not the version's
    assert _runs_outside(tmp_path, seg, {"e.parquet": FileEntry("embeddings", "d", "e.parquet", 3000, 1000, "")}) == 1
    assert _runs_outside(tmp_path, {**seg, "rows": 2999}, {"e.parquet": entry}) == 1  # rows do not add up


def test_maps_are_advised_random_only_for_a_memory_larger_than_ram(tmp_path):
    from lake.ann import AnnParams, Segment, random_reads, write_dataset_segments
    from lake.files import write_table_file

    assert not random_reads(0) and random_reads(1 << 60)
    table, vec = _embeddings(3000)
    write_table_file(tmp_path / "e.parquet", "embeddings", table)
    rec = write_dataset_segments(tmp_path, "x", "d", ["e.parquet"], "t", AnnParams(min_rows=1000))["front"][0]
    q = vec[7].astype(np.float32) / np.linalg.norm(vec[7].astype(np.float32))
    plain, advised = (Segment.open(tmp_path, rec, AnnParams(min_rows=1000), random=r) for r in (False, True))
    np.testing.assert_array_equal(np.asarray(plain.vectors), np.asarray(advised.vectors))
    assert plain.exact(q, 5)[1].tolist() == advised.exact(q, 5)[1].tolist() and 7 in advised.search(q, 5)[1]
