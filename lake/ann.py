"""The full-memory ANN index: one set of immutable files per (dataset, camera) segment, written by the
index stage (one segment per block) and by each append (one small segment per block it touches), and
opened by the runtime (vectors memory-mapped, the compact index read into RAM).

A segment's files, beside each other under data/ann/<encoder>/dataset=<name>/:

    <camera>-<tag>.runs.json    where the segment's float16 rows lie in the embeddings files: runs
                                of (file, byte offset, rows) of their vector pages (lake/vectors.py),
                                mapped in place for the exact scan and rescoring; the lake stores
                                each vector once
    <camera>-<tag>.f16.npy      instead of the runs, for embeddings files not laid out in place (an
                                older lake): a float16 [rows, dim] copy, (episode, step) order
    <camera>-<tag>.ids.parquet  episode_id, step_id of each row (same order)
    <camera>-<tag>.calib.npy    the confidence calibration (`calibration_scores`)
    <camera>-<tag>.ivf          kind "ivf-rabitq" (the default): a faiss IVF over 1-bit RaBitQ codes
                                of the full vectors (~290 B a row in RAM) in faiss's fast-scan
                                layout; a query scans the file's own nprobe lists (the fewest that
                                kept its held-out recall, `tune_nprobe`; else `nprobe`) with an
                                8-bit query, and the best `rescored` rows are rescored exactly from
                                the mapped float16 rows. A file in the plain layout (an older
                                index) is read as well
    <camera>-<tag>.usearch      kind "hnsw": usearch HNSW in float16 (~9 KB a row with its own copy
                                of the vectors; the earlier default, kept as an option)

Only segments of >= min_rows rows get an index; smaller ones are scanned exactly, which is as fast.

Why one index per block and not one over everything with a filter: search stays camera-consistent
and restricted to the routed datasets for free, a block indexes in seconds, and an append writes a
segment of its own rows only (its cost does not grow with the memory). Why IVF-RaBitQ: the HNSW's
graph and float16 copy cost ~9 KB a frame, so 3M frames left RAM; 1-bit RaBitQ codes are ~290 B a
frame and their recall does not hang on the vectors' spectrum the way a learned projection's does
(bench/ann.py: 256 projected dims keep 0.999 of a block's top 50 among 100 candidates on a power-law
spectrum but 0.60 on the bench's isotropic clusters; RaBitQ 0.94 / 0.97 among 200). Measured at 1M
and 3M in bench/retrieval.py (README "Open-X scale").

The file format of the ANN segments, in the lake room below both of its users: the index pipeline
and the append (transforms, flows) write it, the runtime reads it. numpy, pyarrow, usearch and faiss
only (no Beam)."""

from __future__ import annotations

import contextlib
import functools
import hashlib
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from lake.cold import ADVISOR, read_cached
from lake.threads import omp_threads, one_blas_thread
from lake.vectors import (
    MappedRows,
    Run,
    file_runs,
    map_runs,
    prefetch,
    random_access,
    read_runs,
    runs_json,
    sequential,
)
from lake.warm import Warmer
from schemas.names import check_name, inside

SUBCENTROIDS = 32  # routing centres per block (k-means on its sample)
# faiss's fast-scan search that splits one query's probed lists over the OpenMP threads (one heap a
# thread, merged). faiss's default picks a split over queries, which a one-query search cannot use.
# Measured on the 3M bench's biggest segment alone (474k rows, 2 cores, one query repeated): 4.13 ->
# 2.57 ms. Inside a memory's search it ran on one thread until the BLAS limit stopped setting the
# OpenMP count (lake/threads.py): the bench's warm p50 3.1 -> 2.65 ms since. Since 2026-12-23 a
# memory's query splits only soon after its previous one, while the threads are awake
# (`query_threads`; README "Open-X scale" (g)); else its scans run on the calling thread.
FASTSCAN_IMPLEM = 14
# A segment's files as staged FileEntry rows (the index pipeline's output); after the commit they are
# named by the version's artifacts ("ann"), not listed among its tables.
ANN_TABLES = ("ann_vectors", "ann_runs", "ann_ids", "ann_index", "ann_ivf", "ann_calibration")
SUFFIXES = {
    "ann_vectors": (".f16.npy", "vectors"),
    "ann_runs": (".runs.json", "runs"),
    "ann_ids": (".ids.parquet", "ids"),
    "ann_index": (".usearch", "index"),
    "ann_ivf": (".ivf", "ivf"),
    "ann_calibration": (".calib.npy", "calibration"),
}
FILE_KEYS = tuple(key for _, key in SUFFIXES.values())  # the keys of a segment record that name files
INDEX_KEYS = ("index", "ivf")  # a segment record's compact index, by kind
KINDS = ("ivf-rabitq", "hnsw")


# AnnParams' fields that only a search reads (no file depends on them)
SEARCH_FIELDS = (
    "expansion_search",
    "probe_expansion",
    "nprobe",
    "nprobe_tuned",
    "probe_nprobe",
    "probe_candidates",
    "rescore",
    "rescore_per_sqrt",
)


@dataclass(frozen=True)
class AnnParams:
    """How segments are indexed and searched; recorded in the artifact (the build fields are part of
    the index's key; the search fields, SEARCH_FIELDS, are the code's at search time)."""

    kind: str = "ivf-rabitq"
    connectivity: int = 32  # HNSW M
    expansion_add: int = 128  # efConstruction
    expansion_search: int = 64  # ef at query time
    probe_expansion: int = 16  # ef of the one-neighbour probe that decides whether a segment is searched
    min_rows: int = 2048  # segments this large get an index; smaller ones are scanned
    lists_per_sqrt: float = 1.0  # IVF lists = sqrt(rows) (at most rows / 39: k-means wants 39 points a list)
    kmeans_iterations: int = 10
    nprobe: int = 32  # IVF lists scanned per query (at most: a segment's own, `tune_nprobe`, may be fewer)
    nprobe_tuned: bool = True  # a segment scans the lists its index stage chose (False: `nprobe` everywhere)
    tune_loss: float = 0.005  # the held-out recall@50 a segment's fewer lists may lose against nprobe's (`tune_nprobe`)
    probe_nprobe: int = 1  # lists of the probe that decides whether a segment is searched
    probe_candidates: int = 4  # its best codes, rescored: the probe's bound is their best exact score
    rescore: int = 320  # candidates rescored from the float16 vectors (>= k); 300 held 3M recall@50 at 0.9496
    rescore_per_sqrt: float = 0.5  # a large segment rescores more: `rescored` (the 10M bench's 1.58M-row segment)
    query_bits: int = 8  # RaBitQ: the query quantized to 8 bits (faster scan, same recall)
    seed: int = 0  # k-means of the IVF lists and the calibration's draw of held-out frames
    calibration_queries: int = 256  # held-out frames whose best other-episode score calibrates confidence

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown ANN kind {self.kind!r} ({', '.join(KINDS)})")

    @classmethod
    def from_record(cls, params: dict) -> "AnnParams":
        """The params an artifact recorded (one written before `kind` existed is an HNSW's), with the
        code's search fields (SEARCH_FIELDS): they change how a query reads the files, not the files,
        so an index built before a search default changed is searched as a new one is, and is not
        rebuilt for it (flows/index.py compares what this returns)."""
        return cls(**{"kind": "hnsw", **{k: v for k, v in params.items() if k not in SEARCH_FIELDS}})

    def key(self) -> str:
        if self.kind == "hnsw":
            return f"usearch-hnsw-f16|M{self.connectivity}|efc{self.expansion_add}|min{self.min_rows}"
        return (
            f"faiss-ivf-rabitq1-fastscan|lists{self.lists_per_sqrt:g}sqrt|it{self.kmeans_iterations}|seed{self.seed}"
            f"|min{self.min_rows}|tune{self.tune_loss:g}of{self.nprobe}"
        )

    def rescored(self, rows: int, k: int) -> int:
        """Candidates a segment of `rows` rescores for a top k: `rescore`, or rescore_per_sqrt x
        sqrt(rows) in a segment of more than ~410k rows. 1-bit codes rank a bigger segment's
        near-ties worse: recall@50 at 320 rescored was 0.954 at 3M (biggest segment 474k rows) and
        0.872 at 10M (1.58M rows), where 640 gave 0.958 and 960 0.976 (10 queries; warm p50 6.1,
        7.1, 8.2 ms). The square root is fitted to those two sizes, not derived."""
        return max(k, self.rescore, int(round(self.rescore_per_sqrt * np.sqrt(rows))))

    def lists(self, rows: int) -> int:
        return max(1, min(int(round(self.lists_per_sqrt * np.sqrt(rows))), rows // 39))


def build_hnsw(vectors: np.ndarray, params: AnnParams) -> Any:
    """An HNSW over `vectors` (unit rows, stored as float16); row i has key i. Built with every core:
    the graph may differ between builds (threads race to link), its answers to within recall."""
    from usearch.index import Index

    index = Index(
        ndim=int(vectors.shape[1]),
        metric="ip",
        dtype="f16",
        connectivity=params.connectivity,
        expansion_add=params.expansion_add,
        expansion_search=params.expansion_search,
    )
    index.add(np.arange(len(vectors), dtype=np.uint64), _aligned(np.asarray(vectors, np.float16)), threads=0)
    return index


def build_ivf(vectors: np.ndarray, params: AnnParams, held: Optional["HeldOut"] = None) -> Any:
    """A faiss IVF over 1-bit RaBitQ codes of `vectors` (unit rows), inner product; row i has id i.
    The lists are k-means centres of a seeded sample of 39 rows a list (all rows when fewer). The
    codes are in faiss's fast-scan layout (blocks of 32 codes scanned by SIMD table lookups), which
    answers the same candidates as the plain layout (README "Open-X scale"). With `held` (the
    segment's held-out frames) the index's own nprobe, which faiss stores in the file, is the list
    count `tune_nprobe` chooses; else faiss's default 1 (a search then scans `params.nprobe`)."""
    import faiss

    n, dim = vectors.shape
    nlist = params.lists(n)
    index = faiss.IndexIVFRaBitQFastScan(faiss.IndexFlatIP(dim), dim, nlist, faiss.METRIC_INNER_PRODUCT, 32, True, 1)
    index.cp.seed, index.cp.niter = params.seed, params.kmeans_iterations
    index.qb, index.implem = params.query_bits, FASTSCAN_IMPLEM
    take = min(n, 39 * nlist)  # faiss's floor of points a list; more costs k-means time, not recall
    rows = np.sort(np.random.default_rng(params.seed).choice(n, take, replace=False)) if take < n else slice(None)
    index.train(np.ascontiguousarray(vectors[rows], np.float32))
    for start in range(0, n, 65536):  # float32 a chunk at a time: never the whole segment
        index.add(np.ascontiguousarray(vectors[start : start + 65536], np.float32))
    chosen = tune_nprobe(index, vectors, held, params) if held is not None else None
    if chosen is not None:
        index.nprobe = chosen
    return index


NPROBE_STEPS = (8, 12, 16, 24, 32, 48, 64)  # the list counts `tune_nprobe` tries, fewest first
TUNE_QUERIES = 128  # of the calibration's held-out frames, those that tune a segment's nprobe
TUNE_K = 50  # the recall@k they measure: the bench's and the runtime's k


def tune_nprobe(index, vectors, held: "HeldOut", params: AnnParams) -> Optional[int]:
    """The fewest IVF lists (NPROBE_STEPS below `params.nprobe`) whose leave-one-episode-out
    recall@TUNE_K on the held-out frames is within `params.tune_loss` of `params.nprobe` lists', each
    frame searched as a new episode's would be (its own episode's rows dropped from the candidates;
    rescoring the `rescored` best exactly keeps every true top-k row among them). None when no fewer
    lists do (a search then scans `nprobe`, whatever it is at search time), or with fewer than two
    episodes. Why per segment and relative: where a segment's top 50 lies in few lists (even lists,
    or a tight dataset) half the lists or fewer keep its recall; where a cluster fills a few giant
    lists (the bench's biggest isotropic segments) the curve is flat but low, and an absolute recall
    target would never be met (README "Open-X scale" (k))."""
    import faiss

    cap = min(params.nprobe, int(index.nlist))
    if held.top.size == 0 or cap <= 1:
        return None
    q = _unit_rows(vectors[held.tuned])  # the held-out pass's queries, as the runtime's: unit float32
    n = params.rescored(len(vectors), held.top.shape[1])
    own = held.codes[held.tuned]
    wide = n + int(np.bincount(held.codes)[own].max())  # room for the query's own episode's rows

    def recall(nprobe: int) -> float:  # the top k of n candidates holds every true top-k row among them
        search = faiss.IVFSearchParameters()
        search.nprobe = nprobe
        keys = index.search(q, min(wide, len(vectors)), params=search)[1]
        found = (
            np.intersect1d(f[(f >= 0) & (held.codes[np.maximum(f, 0)] != o)][:n], t).size for f, o, t in zip(keys, own, held.top)
        )
        return sum(found) / held.top.size

    floor = recall(cap) - params.tune_loss
    return next((s for s in NPROBE_STEPS if s < cap and recall(s) >= floor), None)


def subcentroids(vectors: np.ndarray, seed: int, k: int = SUBCENTROIDS) -> np.ndarray:
    """Seeded spherical k-means centres (faiss) of a block's sample: the router scores a dataset by
    its best-matching centre, which is right for tight datasets (one centre is enough) and diverse
    ones (some centre is near any of its frames) alike."""
    import faiss

    x = np.ascontiguousarray(vectors, np.float32)
    if len(x) == 0:
        return np.zeros((0, x.shape[1] if x.ndim == 2 else 0), np.float32)
    if len(x) <= k:  # a sample this small routes by its nearest frame
        centres = x
    else:
        kmeans = faiss.Kmeans(
            x.shape[1], k, niter=20, seed=seed, spherical=True, min_points_per_centroid=1, max_points_per_centroid=1 << 20
        )
        kmeans.train(x)
        centres = kmeans.centroids
    return (centres / np.maximum(np.linalg.norm(centres, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def calibration_scores(vectors: np.ndarray, episode_ids: Sequence[str], queries: int, seed: int) -> np.ndarray:
    """How close a new episode of this (dataset, camera) comes to the stored ones: for up to `queries`
    seeded frames, the best cosine to a frame of *another* episode (leave one episode out), sorted.
    A query's best score below most of these says it is unlike this memory's own data
    (runtime/confidence.py). Empty with fewer than two episodes (`held_out`)."""
    return held_out(vectors, episode_ids, queries, seed).calibration


@dataclass(frozen=True)
class HeldOut:
    """A segment's held-out frames, each searched exactly as a new episode's (its own episode left
    out): what calibrates confidence (`best`) and tunes the IVF's nprobe (`top`)."""

    codes: np.ndarray  # each row's episode, as an int
    picked: np.ndarray  # the held-out rows, ascending
    best: np.ndarray  # each picked row's best cosine to another episode's row
    tuned: np.ndarray  # the picked rows that tune nprobe (every other one: TUNE_QUERIES of 256)
    top: np.ndarray  # [len(tuned), k] their k best other-episode rows (empty when k is 0)

    @property
    def calibration(self) -> np.ndarray:
        """The best scores sorted, float32: what a segment stores as its confidence calibration."""
        return np.sort(self.best).astype(np.float32)


def held_out(vectors: np.ndarray, episode_ids: Sequence[str], queries: int, seed: int, k: int = 0) -> HeldOut:
    """Up to `queries` seeded rows' best other-episode cosine and, for TUNE_QUERIES of them, their k
    best other-episode rows: one exact float32 pass in chunks of rows. Measured 7.2 s for 474k x
    2176 float16 rows and 256 queries on 2 cores, most of it numpy's float16 conversion (usearch's
    float16 exact scan of the same: 13.9 s). Nothing picked with fewer than two episodes."""
    codes = np.unique(np.asarray(episode_ids, dtype=object), return_inverse=True)[1].reshape(-1).astype(np.int64)
    none = np.zeros(0, np.int64)
    if len(vectors) == 0 or codes.max() == 0:
        return HeldOut(codes, none, np.zeros(0, np.float32), none, np.zeros((0, k), np.int64))
    picked = np.sort(np.random.default_rng(seed).choice(len(vectors), size=min(queries, len(vectors)), replace=False))
    tuned = np.arange(len(picked))[:: max(1, len(picked) // TUNE_QUERIES)][:TUNE_QUERIES]
    k = min(k, len(vectors) - int(np.bincount(codes)[codes[picked]].max()))
    q = _unit_rows(vectors[picked])
    best = np.full(len(picked), -np.inf, np.float32)
    top_s, top_r = np.full((len(tuned), k), -np.inf, np.float32), np.zeros((len(tuned), k), np.int64)
    for start in range(0, len(vectors), CALIBRATION_CHUNK):
        scores = q @ _unit_rows(vectors[start : start + CALIBRATION_CHUNK]).T
        scores[codes[picked][:, None] == codes[start : start + CALIBRATION_CHUNK][None, :]] = -np.inf
        best = np.maximum(best, scores.max(axis=1))
        if k:
            top_s, top_r = _merged_top(top_s, top_r, scores[tuned], start, k)
    return HeldOut(codes, picked, best, picked[tuned], top_r)


def _merged_top(top_s: np.ndarray, top_r: np.ndarray, scores: np.ndarray, start: int, k: int):
    """The k best (scores, rows) per query of the best so far and a chunk's scores (rows from `start`)."""
    s = np.concatenate([top_s, scores], axis=1)
    keep = np.argpartition(-s, k - 1, axis=1)[:, :k]
    rows = np.where(keep < k, np.take_along_axis(top_r, np.minimum(keep, k - 1), axis=1), start + keep - k)
    return np.take_along_axis(s, keep, axis=1), rows


def _scan(vectors, q16: np.ndarray, k: int, random: bool = True) -> np.ndarray:
    """Rows of the k best by usearch's SIMD float16 brute force over the mapped rows (each part of
    rows read in place, merged); `random`: whether the maps are advised random outside the scan."""
    from usearch.index import MetricKind, search

    parts = vectors.parts if isinstance(vectors, MappedRows) else [vectors]
    starts = vectors.starts if isinstance(vectors, MappedRows) else [0]
    keys, dists = [], []
    for start, part in zip(starts, parts):
        with sequential(part, random):  # readahead on while it is read in order (a random map stays random after)
            for lo in range(0, len(part), SCAN_CHUNK):
                rows = _aligned(part[lo : lo + SCAN_CHUNK])  # a Parquet page's values may start at an odd byte
                m = search(rows, q16, min(k, len(rows)), MetricKind.IP, exact=True, threads=0)
                keys.append(np.asarray(m.keys, np.int64).reshape(-1) + int(start) + lo)
                dists.append(np.asarray(m.distances, np.float32).reshape(-1))
    keys, dists = np.concatenate(keys), np.concatenate(dists)
    return keys[np.argsort(dists, kind="stable")[:k]]


SCAN_CHUNK = 8192  # rows copied to an aligned buffer at a time for usearch (~17 MB at 2176-d)


def _aligned(x) -> np.ndarray:
    """float16 rows usearch accepts: C-contiguous and 2-byte aligned (copied only when not)."""
    return np.require(x, np.float16, ["C_CONTIGUOUS", "ALIGNED"])


def _unit_rows(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


CALIBRATION_CHUNK = 16384


def segment_base(encoder: str, dataset: str, camera: str, key: str) -> str:
    tag = hashlib.sha1(key.encode()).hexdigest()[:12]
    return (
        f"data/ann/{check_name('encoder', encoder)}/dataset={check_name('dataset', dataset)}/{check_name('camera', camera)}-{tag}"
    )


def write_segment(
    out_dir: str | Path,
    base: str,
    vectors: np.ndarray,
    episode_ids: list[str],
    step_ids: np.ndarray,
    params: AnnParams,
    checksums: Optional[dict[str, tuple[int, str]]] = None,
    runs: Optional[Sequence[Run]] = None,
) -> dict[str, Any]:
    """Write one segment's files at out_dir/base.* (out_dir: the lake, or a staging folder in it);
    returns its artifact record, paths relative to out_dir (the lake-relative paths once published).
    With `runs` (where `vectors` lie in the embeddings files, lake/vectors.py) the segment names
    them (.runs.json) and stores no copy; else its rows are written as a .f16.npy.
    `checksums` (when given) receives each file's (bytes, sha256), taken as it is written (the
    usearch file, which usearch writes itself, is hashed right after, from the page cache)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from lake.checksums import HashingFile, file_sha256

    out_dir = Path(out_dir)
    inside(out_dir, base).parent.mkdir(parents=True, exist_ok=True)
    v16 = vectors if runs is not None else np.ascontiguousarray(vectors, np.float16)
    sums = checksums if checksums is not None else {}
    stored = ("runs", ".runs.json") if runs is not None else ("vectors", ".f16.npy")
    with HashingFile(out_dir / f"{base}{stored[1]}") as out:
        if runs is not None:
            out.write(runs_json(runs, v16.shape[1]))
        else:
            np.save(out, v16)
    sums[f"{base}{stored[1]}"] = (out.size, out.digest)
    ids = pa.table({"episode_id": pa.array(episode_ids, pa.string()), "step_id": pa.array(np.asarray(step_ids), pa.int32())})
    with HashingFile(out_dir / f"{base}.ids.parquet") as out:
        pq.write_table(ids, out)
    sums[f"{base}.ids.parquet"] = (out.size, out.digest)
    info: dict[str, Any] = {stored[0]: f"{base}{stored[1]}", "ids": f"{base}.ids.parquet", "rows": int(len(v16))}
    indexed = len(v16) >= params.min_rows and params.kind != "hnsw"
    held = held_out(v16, episode_ids, params.calibration_queries, params.seed, TUNE_K if indexed else 0)
    with HashingFile(out_dir / f"{base}.calib.npy") as out:
        np.save(out, held.calibration)
    sums[f"{base}.calib.npy"] = (out.size, out.digest)
    info["calibration"] = f"{base}.calib.npy"
    if len(v16) >= params.min_rows and params.kind == "hnsw":
        path = out_dir / f"{base}.usearch"
        build_hnsw(v16, params).save(str(path))
        sums[f"{base}.usearch"] = (path.stat().st_size, file_sha256(path))
        info["index"] = f"{base}.usearch"
    elif indexed:
        import faiss

        with HashingFile(out_dir / f"{base}.ivf") as out:
            out.write(faiss.serialize_index(build_ivf(v16, params, held)))
        sums[f"{base}.ivf"] = (out.size, out.digest)
        info["ivf"] = f"{base}.ivf"
    return info


def _sorted_by_episode(table):
    """The table sorted by (episode_id, step_id), sorting the key columns only: the rows are taken
    (~15 ms a 1,000 rows for the vector column) only when they are not in that order already, as
    the embed stage writes them."""
    import pyarrow.compute as pc

    order = pc.sort_indices(
        table.select(["episode_id", "step_id"]), sort_keys=[("episode_id", "ascending"), ("step_id", "ascending")]
    ).to_numpy()
    return table if np.array_equal(order, np.arange(table.num_rows)) else table.take(order)


def block_rows(table) -> dict[str, tuple[np.ndarray, list[str], np.ndarray]]:
    """An embeddings-shaped Arrow table split by camera, each sorted by (episode_id, step_id): the
    same rows in the same order whatever the file layout, so a rebuild gives the same segment."""
    import pyarrow.compute as pc

    out = {}
    cameras = sorted(set(table.column("camera").to_pylist()))
    for cam in cameras:
        sub = table if len(cameras) == 1 else table.filter(pc.equal(table["camera"], cam))
        sub = _sorted_by_episode(sub)
        vec = sub.column("vector").combine_chunks()
        dim = len(vec[0]) if len(vec) else 0
        arr = vec.values.to_numpy(zero_copy_only=False).reshape(-1, dim)
        out[cam] = (arr, sub.column("episode_id").to_pylist(), np.asarray(sub.column("step_id").to_numpy(), np.int32))
    return out


def write_dataset_segments(
    lake: str | Path,
    encoder: str,
    dataset: str,
    paths: list[str],
    key: str,
    params: AnnParams,
    out_prefix: str = "",
    checksums: Optional[dict[str, tuple[int, str]]] = None,
) -> dict[str, list[dict[str, Any]]]:
    """One segment per camera of `dataset` from its embeddings files (lake-relative `paths`), written
    under lake/out_prefix (a staging folder; `staged_entries` lists them for publish_staged)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    lake = Path(lake)
    blocks = mapped_blocks(lake, sorted(paths))
    if blocks is None:  # embeddings not laid out in place (an older lake): the segment keeps a copy
        table = pa.concat_tables([pq.read_table(lake / p, columns=["episode_id", "step_id", "camera", "vector"]) for p in paths])
        blocks = {cam: (vec, eps, steps, None) for cam, (vec, eps, steps) in block_rows(table).items()}
    out_dir = lake / out_prefix if out_prefix else lake
    return {
        cam: [
            write_segment(
                out_dir,
                segment_base(encoder, dataset, cam, f"{params.key()}|{key}|{'|'.join(sorted(paths))}"),
                vec,
                eps,
                steps,
                params,
                checksums,
                runs,
            )
        ]
        for cam, (vec, eps, steps, runs) in blocks.items()
    }


def mapped_blocks(lake: Path, paths: Sequence[str]) -> Optional[dict[str, tuple[Any, list[str], np.ndarray, list[Run]]]]:
    """Per camera, (rows read in place, episode ids, step ids, runs) over the embeddings files in
    `paths` order, each file's rows of a camera in the file's order; None unless every file is laid
    out in place (lake/vectors.py) with each camera's rows contiguous, as the embed stage writes them."""
    import pyarrow.parquet as pq

    per_cam: dict[str, tuple[list, list, list]] = {}
    dim = None
    for rel in paths:
        found = file_runs(lake / rel, rel)
        if found is None or (dim is not None and found[1] and found[0] != dim):
            return None
        dim = found[0] if found[1] else dim
        keys = pq.read_table(lake / rel, columns=["episode_id", "step_id", "camera"])
        cams = np.asarray(keys.column("camera").to_pylist(), dtype=object)
        for cam in sorted(set(cams.tolist())):
            where = np.flatnonzero(cams == cam)
            if where[-1] - where[0] + 1 != len(where):
                return None  # interleaved cameras
            eps, steps, runs = per_cam.setdefault(cam, ([], [], []))
            part = keys.slice(int(where[0]), len(where))
            eps.extend(part.column("episode_id").to_pylist())
            steps.append(np.asarray(part.column("step_id").to_numpy(), np.int32))
            runs.extend(_clip(found[1], int(where[0]), int(where[-1]) + 1, dim))
    return {
        cam: (map_runs(lake, runs, dim), eps, np.concatenate(steps), runs) for cam, (eps, steps, runs) in sorted(per_cam.items())
    }


def _clip(runs: Sequence[tuple[int, Run]], start: int, stop: int, dim: int) -> list[Run]:
    """The parts of a file's row-group runs that hold its rows [start, stop)."""
    out = []
    for first, run in runs:
        lo, hi = max(start, first), min(stop, first + run.rows)
        if lo < hi:
            out.append(Run(run.path, run.offset + (lo - first) * dim * 2, hi - lo))
    return out


def staged_entries(
    staging: str, dataset: str, segments: dict[str, list[dict[str, Any]]], checksums: dict[str, tuple[int, str]]
) -> list:
    """FileEntry rows (tables ANN_TABLES) of one dataset's segment files staged under lake/staging,
    with the (bytes, sha256) `write_segment` took: what publish_staged moves into place and
    `segments_from_entries` reads back."""
    from lake.files import FileEntry

    return [
        FileEntry(table, dataset, f"{staging}/{seg[key]}", seg["rows"], *checksums[seg[key]])
        for segs in segments.values()
        for seg in segs
        for table, (_, key) in SUFFIXES.items()
        if key in seg
    ]


def segments_from_entries(entries) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """{dataset: {camera: [segment record]}} from the published FileEntry rows of ANN_TABLES."""
    by_base: dict[tuple[str, str], dict[str, Any]] = {}
    for entry in entries:
        if entry.table not in SUFFIXES:
            continue
        suffix, key = SUFFIXES[entry.table]
        base = entry.path[: -len(suffix)]
        rec = by_base.setdefault((entry.dataset, base), {"rows": int(entry.rows)})
        rec[key] = entry.path
    out: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for (ds, base), rec in sorted(by_base.items()):
        camera = base.rsplit("/", 1)[1].rsplit("-", 1)[0]
        out.setdefault(ds, {}).setdefault(camera, []).append(rec)
    return out


def segment_rows(lake: Path, record: dict[str, Any], random: bool = False):
    """A published segment's float16 rows, read in place: the embeddings files' pages its runs name,
    or (an older segment) its own .f16.npy, memory-mapped (advised MADV_RANDOM when `random`)."""
    return _mapped(lake, record, random)[0]


def _mapped(lake: Path, record: dict[str, Any], random: bool) -> tuple[Any, list[Run]]:
    """(segment_rows, the runs of lake files they lie in: its runs file's, or its .f16.npy's one run
    after the header)."""
    if "runs" in record:
        runs, dim = read_runs(Path(lake) / record["runs"])
        return map_runs(lake, runs, dim, random), runs
    rows = np.load(Path(lake) / record["vectors"], mmap_mode="r")
    if random:
        random_access(rows)
    return rows, [Run(record["vectors"], int(rows.offset), int(rows.shape[0]))]


def random_reads(vector_bytes: int) -> bool:
    """Whether a memory is larger than RAM for its reads: its vectors exceed 3/4 of this machine's
    RAM. Such a memory's maps are advised MADV_RANDOM, it is not warmed and its gathers prefetch the
    rows they have not gathered before (`Segment._gather`; a smaller one's maps are advised random
    too, while lake/warm.py reads its rows in order: runtime/memory.py). Measured:
    at 10M frames (43.5 GB of vectors, 24 GiB of RAM) readahead around each scattered rescoring
    fault evicted the next query's pages (warm p50 370 ms; advised random 12.2 ms); at 1M (4.4 GB,
    all cached), before the warmer, advised random the first pass's p50 went from 4.1 to 32 ms and
    the p99 after 100 queries from 6.9 to 56 ms (readahead had been reading what later queries use)."""
    import os

    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return False
    return vector_bytes > 0.75 * ram


# --- the runtime's side ------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeIds:
    """Row -> episode id through a dictionary: `names[codes[row]]`."""

    names: list[str]
    codes: np.ndarray

    def __getitem__(self, row: int) -> str:
        return self.names[int(self.codes[row])]

    def take(self, rows: np.ndarray) -> list[str]:
        """The episode ids of `rows`, in their order."""
        names = self.names
        return [names[c] for c in self.codes[rows].tolist()]

    def __len__(self) -> int:
        return len(self.codes)


class Segment:
    """One segment opened for search: vectors memory-mapped or in this process, the compact index (an
    IVF read into RAM, or an HNSW viewed from its file) loaded on first use, ids read on first use.
    Build one with `Segment.open` (a published segment's files) or `Segment.in_memory` (arrays)."""

    def __init__(
        self,
        vectors: np.ndarray,
        params: AnnParams,
        ids_path: Optional[Path] = None,
        ids: Optional[tuple[list[str], np.ndarray]] = None,
        index_path: Optional[Path] = None,
        index: Any = None,
        calibration_path: Optional[Path] = None,
        calibration: Optional[np.ndarray] = None,
        warmer: Optional[Warmer] = None,
        runs: Sequence[Run] = (),
        random: bool = False,
        cold: bool = False,
    ):
        self.vectors = vectors
        self.params = params
        self._ids_path, self._ids = ids_path, ids
        self._index_path, self._index = index_path, index
        self._calibration_path, self._calibration = calibration_path, calibration
        self._warmer, self._runs = warmer, list(runs)  # where the rows lie, for the page cache (`warm`)
        self._searched = False
        # the rows gathered so far (`_gather`), 1 B a row: while the warmer has not read them all, or
        # for good when the memory is larger than RAM (`cold`: no warmer, most rows on disk)
        self._touched = np.zeros(len(vectors), bool) if (warmer is not None and runs) or cold else None
        self._random = random  # its maps advised MADV_RANDOM
        self._f32: Optional[np.ndarray] = None
        self._coarse: Optional[Coarse] = None

    @classmethod
    def open(
        cls,
        lake: Path,
        record: dict[str, Any],
        params: AnnParams,
        random: bool = False,
        warmer: Optional[Warmer] = None,
        cold: bool = False,
    ) -> "Segment":
        """A published segment: its record's files under `lake` (nothing but the vectors' map opened
        now: the embeddings files' pages its runs name, or its own .f16.npy). `random`: advise the
        maps MADV_RANDOM (lake/vectors.py `random_access`; the memory decides, `random_reads`).
        `warmer`: reads the rows into the page cache when asked (`warm`; lake/warm.py). `cold`: the
        memory is larger than RAM, so a gather queues its fresh rows' reads together for good."""
        key = next((k for k in INDEX_KEYS if k in record), None)
        rows, runs = _mapped(lake, record, random)
        warmer = warmer if key else None  # a small segment is scanned whole: nothing to warm ahead
        return cls(
            rows,
            replace(params, kind="hnsw") if key == "index" else params,
            ids_path=lake / record["ids"],
            index_path=lake / record[key] if key else None,
            calibration_path=lake / record["calibration"] if "calibration" in record else None,
            warmer=warmer,
            runs=runs if warmer is not None else (),
            random=random,
            cold=cold and key is not None,  # a small segment is scanned whole, in order
        )

    @classmethod
    def in_memory(
        cls, vectors: np.ndarray, episode_ids: list[str], step_ids: np.ndarray, params: Optional[AnnParams] = None
    ) -> "Segment":
        """A segment over arrays in this process (an index built here when `params` is given and the
        segment is large enough)."""
        v16 = np.ascontiguousarray(vectors, np.float16)
        index, calibration = None, None
        indexed = params is not None and len(v16) >= params.min_rows
        if indexed and params.kind == "hnsw":
            index = build_hnsw(v16, params)
        elif indexed:  # one held-out pass: nprobe and calibration
            held = held_out(v16, episode_ids, params.calibration_queries, params.seed, TUNE_K)
            index, calibration = build_ivf(v16, params, held), held.calibration
        ids = (list(episode_ids), np.asarray(step_ids))
        return cls(v16, params or AnnParams(), ids=ids, index=index, calibration=calibration)

    def __len__(self) -> int:
        return int(self.vectors.shape[0])

    @property
    def index(self):
        """The compact index, read on first use together with the ids (the segment's part in RAM).
        Read instead when a result first named one of its rows, the ids' Parquet cost up to ~15 ms
        of one query late in the 3M bench's cold pass (README "Open-X scale")."""
        if self._index is None and self._index_path is not None:
            self.ids()
            if self.params.kind == "hnsw":
                from usearch.index import Index

                self._index = Index.restore(str(self._index_path), view=True)
                self._index.expansion_search = self.params.expansion_search
            else:
                import faiss

                self._index = faiss.read_index(str(self._index_path))
                if isinstance(self._index, faiss.IndexIVFFastScan):
                    self._index.implem = FASTSCAN_IMPLEM  # a search setting: not in the file
        return self._index

    @property
    def calibration(self) -> Optional[np.ndarray]:
        """Sorted leave-one-episode-out best scores (`calibration_scores`): a published segment's
        file, or computed on first use for one in memory; None for a file written before they existed."""
        if self._calibration is None and self._calibration_path is not None:
            self._calibration = np.load(self._calibration_path)
        elif self._calibration is None and self._ids_path is None and self._ids is not None:
            self._calibration = calibration_scores(self.vectors, self._ids[0], self.params.calibration_queries, self.params.seed)
        return self._calibration

    def ids(self) -> tuple[Any, np.ndarray]:
        """(episode ids, step ids) by row: a published segment's episode ids dictionary-encoded
        (int32 codes + one string per episode, ~4 B a row instead of a Python string's ~60)."""
        if self._ids is None:
            import pyarrow.parquet as pq

            table = pq.read_table(self._ids_path)
            episodes = table.column("episode_id").combine_chunks().dictionary_encode()
            self._ids = (
                EpisodeIds(episodes.dictionary.to_pylist(), np.asarray(episodes.indices.to_numpy(), np.int32)),
                np.asarray(table.column("step_id").to_numpy(), np.int32),
            )
        return self._ids

    def _small(self) -> np.ndarray:
        """A small segment's rows as unit float32, kept: numpy's float16 conversion costs ~6 ns an
        element here, so a segment below min_rows is converted once, not at every query."""
        if self._f32 is None:
            stored = np.asarray(self.vectors, np.float32)
            self._f32 = stored / np.maximum(np.linalg.norm(stored, axis=1, keepdims=True), 1e-12)
        return self._f32

    def exact(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(scores, rows) of the k best rows. A large segment: usearch's float16 brute force over the
        mapped vectors, then the k found rows scored in float32; a small one: its float32 copy."""
        k, q = min(k, len(self)), Query.of(q)
        if k == 0:
            return np.zeros(0, np.float32), np.zeros(0, np.int64)
        if len(self) < self.params.min_rows:
            scores = self._small() @ q.vector
            rows = np.argpartition(-scores, k - 1)[:k] if len(scores) > k else np.arange(len(scores))
            return scores[rows], rows
        return self._rescore(q, _scan(self.vectors, q.f16, k, self._random))

    @one_blas_thread()  # faiss's threads split the scan: no spinning BLAS workers beside them
    def search(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(scores, rows): through the index when the segment has one, else exact. An HNSW's scores
        are its float16 distances; an IVF's candidates (its `rescored` best by their codes) are
        rescored exactly and the k best kept. `q`: a unit vector or its `Query`."""
        index, q = self.index, Query.of(q)
        if index is None:
            return self.exact(q, k)
        found = self._search(index, q, k)
        if not self._searched:  # first searched in full: its rows read before the other segments',
            self._searched = True  # after this query's own reads (a probe reads 4 rows: not counted)
            self.warm(first=True)
        return found

    def warm(self, first: bool = False) -> None:
        """Queue the segment's rows to be read into the page cache by its memory's warmer, before
        the rows queued so far when `first` (lake/warm.py); nothing without a warmer."""
        if self._warmer is None or not self._runs:
            return
        self._warmer.add(self._runs, int(self.vectors.shape[1]), first)

    def _search(self, index, q: Query, k: int) -> tuple[np.ndarray, np.ndarray]:
        if self.params.kind == "hnsw":
            m = index.search(q.f16, min(k, len(self)), threads=1)
            return 1.0 - np.asarray(m.distances, np.float32), np.asarray(m.keys, np.int64)
        keys, estimates = self._candidates(q, self.params.rescored(len(self), k), self.nprobe)
        order = np.argsort(keys, kind="stable")
        rows, estimates = keys[order], estimates[order]
        if len(rows) <= k:
            return self._rescore(q, rows, estimates)
        block, late = self._gather(rows, estimates)
        if late is not None:  # the query's wait spent: the rows not read yet ranked by their codes
            scores = _with_estimates(_scores(block, q), estimates, late)
            kept = np.sort(np.argpartition(-scores, k - 1)[:k])
            return scores[kept], rows[kept]
        from usearch.index import MetricKind, search

        # ranked by usearch's SIMD float16 scan of the gathered rows (4x numpy's float32 conversion),
        # the k kept scored in float32 like exact mode's (from the rows gathered, not read again)
        block = np.ascontiguousarray(block)
        m = search(block, q.f16, k, MetricKind.IP, exact=True, threads=1)
        kept = np.sort(np.asarray(m.keys, np.int64))
        return _scores(block[kept], q), rows[kept]

    def _candidates(self, q, n: int, nprobe: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows, estimated scores) of the n best codes over the `nprobe` lists nearest q (a vector or
        its `Query`), best first: the IVF's estimates of the inner products, the scale `_scores` gives."""
        import faiss

        q = Query.of(q)
        if isinstance(self.index, faiss.IndexIVFFastScan):  # the query's bits are the index's own
            params = faiss.IVFSearchParameters()
        else:  # a plain IVF-RaBitQ file (an index built before the fast-scan layout)
            params = faiss.IVFRaBitQSearchParameters()
            params.qb = self.params.query_bits
        lists, dis = self.coarse.nearest(q, nprobe)
        params.nprobe, k = len(lists), min(n, len(self))
        scores, keys = np.empty(k, np.float32), np.empty(k, np.int64)
        ptr = faiss.swig_ptr  # the C call: faiss's Python wrapper of search_preassigned takes no params
        with omp_threads(_scan_threads()):
            self.index.search_preassigned_c(1, ptr(q.f32), k, ptr(lists), ptr(dis), ptr(scores), ptr(keys), False, params)
        found = keys >= 0
        return keys[found], scores[found]

    @property
    def nprobe(self) -> int:
        """Lists a full search scans: the IVF file's own nprobe (its index stage's choice,
        `tune_nprobe`), at most `params.nprobe`; `params.nprobe` for a file written before the choice
        (faiss's default, 1) or with `nprobe_tuned` off."""
        own = int(getattr(self.index, "nprobe", 1))
        return min(own, self.params.nprobe) if self.params.nprobe_tuned and own > 1 else self.params.nprobe

    @property
    def coarse(self) -> "Coarse":
        """The IVF's coarse step (`Coarse`), made from its quantizer on first use."""
        if self._coarse is None:
            self._coarse = Coarse.of(self.index)
        return self._coarse

    @one_blas_thread()
    def best_score(self, q) -> float:
        """The segment's best score for q by a cheap probe (HNSW: one neighbour at ef
        `probe_expansion`, ef and not k setting a search's cost; IVF: the `probe_candidates` best codes
        of `probe_nprobe` lists, rescored exactly): the score of a row it holds, so a lower bound of its
        true best, and close to it. +inf without an index (a small segment is scanned exactly, which
        costs less than deciding)."""
        index, q = self.index, Query.of(q)
        if index is None:
            return float("inf")
        if self.params.kind != "hnsw":
            rows, estimates = self._candidates(q, self.params.probe_candidates, self.params.probe_nprobe)
            return float(self._rescore(q, rows, estimates)[0].max()) if len(rows) else float("-inf")
        index.expansion_search = self.params.probe_expansion
        try:
            m = index.search(q.f16, 1, threads=1)
        finally:
            index.expansion_search = self.params.expansion_search
        return float(1.0 - np.asarray(m.distances, np.float32).reshape(-1)[0]) if len(m.keys) else float("-inf")

    def _rescore(self, q: Query, keys, estimates: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
        """Scores of the found rows in float32 (the stored float16 vectors, renormalised, against the
        float32 query): exact mode's scores equal a float32 scan's. With the rows' `estimates` (their
        codes'), a row not read when the query's wait was spent (`query_wait`) keeps its estimate."""
        keys = np.asarray(keys, np.int64)
        order = np.argsort(keys, kind="stable")  # ascending: one forward pass over the mapped file
        rows = keys[order]
        estimates = None if estimates is None else np.asarray(estimates, np.float32)[order]
        block, late = self._gather(rows, estimates)
        scores = _scores(block, q)
        if late is not None:
            scores = _with_estimates(scores, estimates, late)
        return scores, rows

    def _gather(self, rows: np.ndarray, estimates: Optional[np.ndarray] = None) -> tuple[np.ndarray, Optional[np.ndarray]]:
        """(the rows (ascending), None) or, given the rows' `estimates` (their codes') when the query
        has a wait budget (`query_wait`), (the rows, a mask of those not read when it ran out: zeros
        in the block). Until the memory's warmer has read its whole queue, or always in a memory
        larger than RAM, the reads of the rows no earlier gather took are queued together first
        (lake/vectors.py `prefetch`): a cold query's ~350 rows then wait on the disk once, not one
        fault after another, and a row gathered before (mapped since) costs no call (README "Open-X
        scale" (g), (h)). With a wait budget, the fresh rows' reads are queued by a background
        thread instead and the rows read as they land without waiting (lake/cold.py), looked for
        again every COLD_POLL_S until all are read, or the disk has not moved for what is left of
        the budget (`query_wait`); a row still unread is counted late and asked for again by the
        next gather that needs it."""
        budget = getattr(_QUERY, "budget", None) if estimates is not None else None
        if self._touched is None:
            return self.vectors[rows], None
        if self._warmer is not None and self._warmer.finished:
            self._touched = None  # all of it in the page cache: nothing more to track
            return self.vectors[rows], None
        fresh = ~self._touched[rows]
        self._touched[rows[fresh]] = True
        if budget is None or not fresh.any():
            prefetch(self.vectors, rows[fresh])
            return self.vectors[rows], None
        return self._gather_by(rows, fresh, budget, estimates)

    def _gather_by(
        self, rows: np.ndarray, fresh: np.ndarray, budget: "ColdBudget", estimates: np.ndarray
    ) -> tuple[np.ndarray, Optional[np.ndarray]]:
        block = np.empty((len(rows), self.vectors.shape[1]), np.float16)
        late, started = fresh.copy(), time.monotonic()
        best_first = np.flatnonzero(fresh)
        best_first = best_first[np.argsort(-estimates[best_first], kind="stable")]
        ticket, total = ADVISOR.advise(self.vectors, rows, best_first), len(best_first)  # lake/cold.py
        progress, since = -1, started
        while True:
            late &= ~read_cached(self.vectors, rows, block, late & ticket.ready(len(rows)))
            now = time.monotonic()
            moved = ticket.done + total - int(late.sum())  # reads queued, rows landed: the disk is moving
            if moved > progress:
                progress, since = moved, now
            if not late.any() or now - since >= budget.wait_s or now - started >= budget.cap_s:
                break
            time.sleep(COLD_POLL_S)
        budget.spend(now - since, now - started)
        ticket.cancelled = True  # (queued already, or not needed again by this gather)
        read = ~late  # gathered through the map, cached now: a pread copies without mapping the
        block[read] = self.vectors[rows[read]]  # pages, and the next query touching them faulted instead (+1.2-1.9 ms)
        if not late.any():
            return block, None
        block[late] = 0
        self._touched[rows[late]] = False  # queued, not read: the next gather asks again
        budget.late_rows += int(late.sum())
        return block, late


def _with_estimates(scores: np.ndarray, estimates: np.ndarray, late: np.ndarray) -> np.ndarray:
    """`scores` with each late row's replaced by its estimate less the median amount the rows read
    were over-estimated: the best of n noisy estimates run high (0.03 over the exact among a 20k-row
    segment's 320 best here), and a late row ranked by its raw estimate would push out rows scored
    exactly."""
    read = ~late
    shift = float(np.median(estimates[read] - scores[read])) if read.any() else 0.0
    scores[late] = estimates[late] - shift
    return scores


COLD_POLL_S = 0.0005  # how often a cold gather with a wait budget looks again for its rows
COLD_CAP_S = 0.5  # however steadily its rows land, a query with a wait budget waits at most this in all


@dataclass
class ColdBudget:
    """A query's wait budget (`query_wait`): how long its gathers may still wait on a disk that
    does not move (`wait_s`: no read queued, no row landed; spent by each gather's last still
    spell), how long they may wait in all (`cap_s`), and the rows scored by their codes' estimates
    because the disk had not read them when either ran out (`Segment._gather`)."""

    wait_s: float
    cap_s: float = COLD_CAP_S
    late_rows: int = 0

    def spend(self, still_s: float, waited_s: float) -> None:
        self.wait_s = max(0.0, self.wait_s - still_s)
        self.cap_s = max(0.0, self.cap_s - waited_s)


@contextlib.contextmanager
def query_wait(seconds: Optional[float]):
    """The gathers of this thread's segments while it holds the context wait for rows the disk has
    not read yet only while the disk moves: once `seconds` pass with no read queued and no row
    landed (a stall), or COLD_CAP_S in all, the rows still unread are scored by their codes'
    estimates (None: as long as the disk takes). Yields the `ColdBudget` (None without one), whose
    `late_rows` count those rows. Only waiting for rows spends it, not reading a segment's index on
    first use. A memory holds it for each query when its `cold_wait_ms` is set (runtime/memory.py).
    Why: on this machine's disk a burst of reads stalls 100-260 ms now and then (README "Open-X
    scale" (l)), and a robot at 10 Hz would rather act on a few estimated scores than wait; a budget
    of all waiting cut a slow disk as it cut a stall ((m)), this one waits while rows land ((n):
    the first queries' late rows were then the device itself standing still). A warm memory's rows
    are all cached, so it never applies there."""
    before = getattr(_QUERY, "budget", None)
    _QUERY.budget = ColdBudget(seconds) if seconds is not None else None
    try:
        yield _QUERY.budget
    finally:
        _QUERY.budget = before


SPLIT_WITHIN_S = 0.01  # a query's scans split their lists over threads only this soon after the last query
_QUERY = threading.local()  # the current query's scan threads (`query_threads`) and wait budget (`query_wait`)


@contextlib.contextmanager
def query_threads(threads: int):
    """The OpenMP threads every scan of this thread uses while it holds the context (0: faiss's own
    count; without the context a scan uses faiss's count). A memory holds it for each query (runtime/memory.py):
    all threads when its last query ended less than SPLIT_WITHIN_S ago and its warmer is not reading
    (lake/warm.py: the second core is the warmer's), one otherwise. Why: a split
    over threads that have gone to sleep waits for them to wake, and that cost ~10 ms a query here
    after 30-100 ms of idle (lake/threads.py `omp_threads`); back to back the split halves a big
    segment's scan."""
    before = getattr(_QUERY, "threads", None)
    _QUERY.threads = threads
    try:
        yield
    finally:
        _QUERY.threads = before


def _scan_threads() -> int:
    import faiss

    chosen = getattr(_QUERY, "threads", None)
    return chosen if chosen else faiss.omp_get_max_threads()


LO_SCALE = 2048.0  # 2^11: exact to multiply by and divide by


@dataclass(frozen=True, eq=False)  # compared by identity: its fields are arrays
class Query:
    """A query vector in every form a segment's search reads: float32 [1, dim] (faiss, numpy),
    float16 (usearch), and the float16 halves `_scores` multiplies (q = hi + lo / LO_SCALE). Made once
    per memory search (`Query.of`) and passed to every segment it touches: the split cost ~25 us and
    was redone at each of a query's 3-4 rescorings (its probes' and its full search's)."""

    f32: np.ndarray  # float32 [1, dim], C-contiguous
    f16: np.ndarray  # float16 [dim]
    hi: np.ndarray  # float16 [1, dim]: the float32 value's top 10 mantissa bits, a float16's
    lo: np.ndarray  # float16 [1, dim]: the remainder scaled by 2^11 out of float16's subnormal range

    @classmethod
    def of(cls, q) -> "Query":
        if isinstance(q, Query):
            return q
        q32 = np.ascontiguousarray(np.asarray(q, np.float32).reshape(1, -1))
        hi32 = (q32.view(np.uint32) & np.uint32(0xFFFFE000)).view(np.float32)
        # (numpy converts subnormals 30x slower: hence lo's scale)
        hi, lo = hi32.astype(np.float16), ((q32 - hi32) * LO_SCALE).astype(np.float16)
        return cls(q32, q32[0].astype(np.float16), hi, lo)

    @property
    def vector(self) -> np.ndarray:
        """float32 [dim]."""
        return self.f32[0]

    @functools.cached_property
    def int8(self) -> np.ndarray:
        """int8 [1, dim]: q scaled so its largest component is 127, rounded (`Coarse.nearest`'s
        shortlist; made once for the query's 3 coarse steps, ~15 us each here)."""
        q = self.f32
        return np.round(q * (127.0 / max(float(np.abs(q).max()), 1e-12))).astype(np.int8)


def _scores(stored16: np.ndarray, q) -> np.ndarray:
    """float32 scores of float16 rows, renormalised, against the float32 query (a vector or a
    `Query`), by numkong's SIMD float16 dot products: the query split in two float16 halves (q = hi
    + lo, ~22 bits kept), so the scores stay within ~1e-7 of a float32 computation. numpy's float16
    -> float32 conversion made the old way 8x slower (50 rows x 2176: 0.25 -> 0.03 ms)."""
    import numkong

    stored16 = np.ascontiguousarray(stored16, np.float16)
    if len(stored16) == 0:
        return np.zeros(0, np.float32)
    q = Query.of(q)
    dots = np.asarray(numkong.cdist(q.hi, stored16, "dot")) + np.asarray(numkong.cdist(q.lo, stored16, "dot")) / LO_SCALE
    norms = np.sqrt(np.asarray(numkong.dot(stored16, stored16)))
    return (dots.reshape(-1) / np.maximum(norms, 1e-12)).astype(np.float32)


COARSE_SLACK = 8  # lists beyond nprobe whose int8 score is checked exactly


@dataclass(frozen=True)
class Coarse:
    """An IVF's coarse step: which lists a query scans. faiss's flat quantizer reads every centre in
    float32 for each query (688 x 2176 x 4 B = 6 MB in the 3M bench's biggest segment: 0.27 ms, most
    of a probe's cost). Here the centres' int8 copy (a scale each) ranks them (numkong's SIMD int8
    dot products: 0.05 ms), and the nprobe + COARSE_SLACK best are scored exactly in float32 against
    the quantizer's own centres (read in place): the same lists and the same centre scores the IVF's
    estimates add to its codes', unless the int8 ranking put a true top-nprobe list below the slack."""

    centres: np.ndarray  # float32 [nlist, dim], a view of the quantizer's storage
    codes: np.ndarray  # int8 [nlist, dim]
    scales: np.ndarray  # float32 [nlist]: centre ~= codes * scale
    owner: Any  # the index whose quantizer `centres` views (kept alive with it)

    @classmethod
    def of(cls, index) -> "Coarse":
        import faiss

        quantizer = faiss.downcast_index(index.quantizer)
        nlist, dim = quantizer.ntotal, quantizer.d
        centres = faiss.rev_swig_ptr(quantizer.get_xb(), nlist * dim).reshape(nlist, dim)
        scales = np.maximum(np.abs(centres).max(axis=1), 1e-12) / 127.0
        codes = np.round(centres / scales[:, None]).astype(np.int8)
        return cls(centres, codes, scales.astype(np.float32), index)

    def nearest(self, q, nprobe: int) -> tuple[np.ndarray, np.ndarray]:
        """(lists, inner products) of the `nprobe` centres nearest `q` (float32 [dim] or a `Query`),
        best first."""
        import numkong

        nlist, q = len(self.codes), Query.of(q)
        wide = min(nlist, nprobe + COARSE_SLACK)
        if wide < nlist:
            approx = np.asarray(numkong.cdist(q.int8, self.codes, "dot")).reshape(-1) * self.scales
            shortlist = np.argpartition(-approx, wide - 1)[:wide]
        else:
            shortlist = np.arange(nlist)
        exact = self.centres[shortlist] @ q.vector
        best = np.argsort(-exact, kind="stable")[: min(nprobe, nlist)]
        return shortlist[best].astype(np.int64), exact[best].astype(np.float32)
