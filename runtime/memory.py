"""The memory as the runtime sees it: centroids, sampled local indexes and the full-memory ANN
segments of one encoder in one lake version, searched three ways.

- `hierarchical` (the paper's Stage 2-3): route to the top m datasets -> k-NN in each one's sampled
  local index -> pool -> top K.
- `filtered`: route to the top m datasets, then k-NN over all their frames: each (dataset, camera)
  segment's usearch HNSW (float16) or an exact scan of a small segment (here), or Qdrant with a dataset filter; no recall is lost to sampling.
- `exact`: a scan of every memory-mapped float16 vector (usearch's SIMD brute force); the ground truth.
Camera-consistent by default: only frames (and centroids) of the query's camera role.

Opening maps files (lake/ann.py): no vector is copied into the heap until a query reads it. A
version indexed before the ANN segments existed (or not indexed) is served from its embeddings
files, read on first use, with exact scans. A memory whose vectors fit in RAM reads its segments'
rows into the page cache in runs, in the background, the ones searched first (lake/warm.py).

Routing (the first stage of `hierarchical` and `filtered`): `subcentroid` (the default) scores a
dataset by its best-matching k-means centre of its sample (lake/ann.py `subcentroids`), right
for tight and diverse datasets alike; `centroid` ranks by cos(q, c), the paper's eq. 3;
`calibrated` by (cos(q, c) - mean) / spread of the dataset's own frames' cosine to c. Measured
(bench/retrieval.py): a z-score discards the absolute similarity, so a tight dataset that matches
well loses to a diffuse dataset's noise; one mean vector cannot stand for a diverse dataset."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from catalog.artifacts import AnnArtifact, IndexArtifact
from lake.ann import SPLIT_WITHIN_S, AnnParams, Query, Segment, query_threads, query_wait, random_reads, subcentroids
from lake.threads import one_blas_thread
from lake.vectors import Run, map_runs
from lake.warm import Warmer
from schemas.defaults import DEFAULT_ROUTER, MODES, ROUTERS, SEARCH_K, SEARCH_M, SEARCH_MODE
from schemas.errors import RTCacheError

ROUTE_MIN_STD = 1e-3  # a dataset of identical frames: typical only of itself, not infinitely so


@dataclass(frozen=True)
class Neighbour:
    score: float
    dataset: str
    episode_id: str
    step_id: int
    camera: str


@dataclass
class Block:
    """Vectors of one (dataset, camera) with their ids; float32 rows, unit norm."""

    dataset: str
    camera: str
    episodes: list
    steps: np.ndarray
    vectors: np.ndarray


def _unit(vectors: np.ndarray) -> np.ndarray:
    vectors = np.asarray(vectors, dtype=np.float32)
    return vectors / np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), 1e-12)


class Memory:
    probe_segments = True  # filtered: probe routed segments and skip those that cannot contribute (bench/retrieval measures both)
    # every segment's rows read into the page cache in runs in the background from the first
    # query, the ones searched first, when the memory's vectors fit in RAM (lake/warm.py;
    # bench/retrieval.py --no-warm measures without)
    warm_segments = True
    # filtered: a query waits for rows the disk has not read yet until it has stood still this
    # long (ms; no read queued, no row landed) or 500 ms in all, and ranks those left by their
    # codes' estimates (lake/ann.py `query_wait`;
    # the count in the timing's `late_rows`); None: it waits for the disk (bench/retrieval.py --cold-wait-ms)
    cold_wait_ms: Optional[float] = None

    def __init__(
        self,
        encoder: str,
        version,
        dim: int,
        centroids: Optional[list[dict]],
        *,
        root: Optional[str] = None,
        outputs: Sequence[str] = (),
        index: Optional[IndexArtifact] = None,
        ann: Optional[AnnArtifact] = None,
        ann_params: Optional[AnnParams] = None,
        segments: Optional[dict[tuple[str, str], list[Segment]]] = None,
        local: Sequence[Block] = (),
        synthetic: bool = False,
    ):
        """One constructor; `open` (a lake version) and `from_blocks` (in-process arrays) are its
        factories. `centroids` are (dataset, camera | None, count, vector) rows; None: computed from
        the segments' own vectors (a version not indexed yet). `segments` None: opened from the ANN
        artifact (or the embeddings files) at first use."""
        self.root = root
        self.encoder = encoder
        self.version = version
        self.dim = int(dim)
        self._outputs = tuple(outputs)
        self._index = index
        self._index_stats = index.datasets if index else {}
        self._synthetic = synthetic
        self._ann = ann
        self.ann_params = ann_params or (AnnParams.from_record(ann.params) if ann else AnnParams())
        self._segments = dict(segments) if segments is not None else {}
        self._all_loaded = segments is not None
        self._local = {(block.dataset, block.camera): block for block in local}
        self._calibrations: dict[tuple[str, str], Optional[np.ndarray]] = {}
        self._route: dict[tuple[str, Optional[str]], tuple[float, float]] = {}
        self._centres: dict[tuple[str, str], np.ndarray] = {}
        self._centre_matrix: dict[Optional[str], tuple[np.ndarray, np.ndarray]] = {}
        self.warmer: Optional[Warmer] = None  # set when the segments are opened (`_all_segments`)
        self._last_knn = float("-inf")  # when this memory's last k-NN ended (time.monotonic): `query_threads`
        self._set_centroids(centroids if centroids is not None else self._centroids_from_embeddings())

    @classmethod
    def open(cls, root: str, encoder: str, version: Optional[str] = None) -> "Memory":
        """The memory of `encoder` in a lake version (the current one by default): its files are
        mapped at first use, nothing is read into the heap but the centroids."""
        from catalog.versions import get_version, require_readable

        ver = require_readable(get_version(root, version))
        emb = ver.artifacts.embeddings.get(encoder)
        if emb is None:
            raise RTCacheError(f"memory {ver.id} has no embeddings for encoder {encoder!r}: run `rtcache embed`")
        index = ver.artifacts.index.get(encoder)
        rows = _centroid_rows(root, ver, index)
        ann = ver.artifacts.ann.get(encoder)
        return cls(encoder, ver, emb.dim, rows or None, root=root, outputs=emb.outputs, index=index, ann=ann)

    @classmethod
    def from_blocks(
        cls,
        encoder: str,
        full: list[Block],
        local: list[Block],
        version_id: str = "in-memory",
        ann: bool = True,
        params: Optional[AnnParams] = None,
    ) -> "Memory":
        """A memory over in-process arrays (benchmarks, synthetic memories): same search code. Blocks of
        at least min_rows rows get an index of `params`' kind (built here) unless `ann` is False."""
        from types import SimpleNamespace

        params = params or AnnParams()
        segments = {
            (block.dataset, block.camera): [
                Segment.in_memory(_unit(block.vectors), block.episodes, np.asarray(block.steps), params if ann else None)
            ]
            for block in full
        }
        rows = []
        for ds in sorted({block.dataset for block in full}):
            blocks = [block for block in full if block.dataset == ds]
            for block in blocks:
                rows.append({"dataset": ds, "camera": block.camera, "count": len(block.steps), "vector": block.vectors.mean(0)})
            allv = np.concatenate([block.vectors for block in blocks])
            rows.append({"dataset": ds, "camera": None, "count": len(allv), "vector": allv.mean(0)})
        version = SimpleNamespace(id=version_id)
        dim = full[0].vectors.shape[1]
        return cls(encoder, version, dim, rows, ann_params=params, segments=segments, local=local, synthetic=True)

    # --- loading -------------------------------------------------------------------------------
    def _lake(self):
        from lake.files import lake_dir

        return lake_dir(self.root)

    def _set_centroids(self, rows: list[dict]) -> None:
        if not rows:
            raise RTCacheError(f"memory {self.version.id} is empty for encoder {self.encoder!r}")
        self.cameras = sorted({r["camera"] for r in rows if r["camera"] is not None})
        self._cent_keys = [(r["dataset"], r["camera"]) for r in rows]
        self._cent = _unit(np.asarray([r["vector"] for r in rows], dtype=np.float64))

    def _centroids_from_embeddings(self) -> list[dict]:
        rows = []
        segments = self._all_segments()
        for ds in sorted({d for d, _ in segments}):
            blocks = [(cam, segs) for (d, cam), segs in segments.items() if d == ds]
            sums = []
            for cam, segs in blocks:
                total = sum(np.asarray(s.vectors, np.float64).sum(0) for s in segs)
                n = sum(len(s) for s in segs)
                rows.append({"dataset": ds, "camera": cam, "count": n, "vector": total / max(n, 1)})
                sums.append((total, n))
            n = sum(c for _, c in sums)
            rows.append({"dataset": ds, "camera": None, "count": n, "vector": sum(t for t, _ in sums) / max(n, 1)})
        return rows

    def _all_segments(self) -> dict[tuple[str, str], list[Segment]]:
        """Every (dataset, camera)'s segments: the ANN artifact's files, memory-mapped; lacking one,
        the embeddings files read into float32 blocks (exact scans)."""
        if self._all_loaded:
            return self._segments
        if self._ann:
            lake = self._lake()
            large = random_reads(sum(f.bytes for f in self.version.files("embeddings")))
            self.warmer = Warmer(lake) if self.warm_segments and not large else None
            # a query's faults read its own pages only (maps advised random) when the memory is
            # larger than RAM, or when the warmer reads the rows in runs and a query's gather
            # queues its own rows' reads together (lake/warm.py)
            random = large or self.warmer is not None
            for ds, cams in sorted(self._ann.datasets.items()):
                for cam, recs in sorted(cams.items()):
                    self._segments[(ds, cam)] = [
                        Segment.open(lake, r, self.ann_params, random, self.warmer, cold=large) for r in recs
                    ]
            largest = sorted((seg for segs in self._segments.values() for seg in segs), key=len, reverse=True)
            for seg in largest:
                seg.warm()  # the largest first; a segment searched jumps the queue (Segment.search)
        else:
            self._segments_from_embeddings()
        self._all_loaded = True
        return self._segments

    def _segments_from_embeddings(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        from lake.ann import block_rows

        outputs = set(self._outputs)
        tables = [
            pq.read_table(self._lake() / f.path, columns=["dataset", "episode_id", "step_id", "camera", "vector"])
            for f in self.version.files("embeddings")
            if f.path in outputs
        ]
        if not tables:
            return
        import pyarrow.compute as pc

        table = pa.concat_tables(tables)
        for ds in sorted(set(table.column("dataset").to_pylist())):
            for cam, (vec, eps, steps) in block_rows(table.filter(pc.equal(table["dataset"], ds))).items():
                self._segments[(ds, cam)] = [Segment.in_memory(vec, eps, steps)]  # float16 as stored; scans renormalise

    def _local_block(self, ds: str, cam: str) -> Optional[Block]:
        import pyarrow.parquet as pq

        if (ds, cam) not in self._local:
            info = self._index_stats.get(ds, {}).get(cam)
            if not info or not ({"vectors", "runs"} & set(info)):
                return None
            vec = (
                map_runs(self._lake(), [Run(*r) for r in info["runs"]], int(info["dim"]))
                if "runs" in info
                else np.load(self._lake() / info["vectors"], mmap_mode="r")
            )  # the sample's rows in the local-index file itself, or an older sidecar's copy
            ids = pq.read_table(self._lake() / info["ids"])
            self._local[(ds, cam)] = Block(
                ds, cam, ids.column("episode_id").to_pylist(), np.asarray(ids.column("step_id").to_pylist()), _unit(vec)
            )
        return self._local[(ds, cam)]

    def exclude_datasets(self, datasets: set[str]) -> None:
        """Hide datasets from every search mode (a zero-shot evaluation removes the in-domain data)."""
        keep = [i for i, (d, _) in enumerate(self._cent_keys) if d not in datasets]
        self._cent_keys = [self._cent_keys[i] for i in keep]
        self._cent = self._cent[keep]
        self._all_segments()
        self._segments = {k: s for k, s in self._segments.items() if k[0] not in datasets}
        self._local = {k: b for k, b in self._local.items() if k[0] not in datasets}
        self._centre_matrix = {}
        self.cameras = sorted({c for _, c in self._cent_keys if c is not None})
        if not self._cent_keys:
            raise RTCacheError(f"memory {self.version.id} holds nothing but {', '.join(sorted(datasets))}")

    # --- routing -------------------------------------------------------------------------------
    def route_stats(self, i: int) -> tuple[float, float]:
        """(mean, spread) of centroid `i`'s own frames' cosine to it: from the index artifact, else
        measured now on the dataset's sample (or on all its frames when it has no local index)."""
        key = self._cent_keys[i]
        if key not in self._route:
            ds, cam = key
            info = self._index_stats.get(ds, {}).get(cam if cam is not None else "_dataset", {})
            if "route_std" in info:
                self._route[key] = (float(info["route_mean"]), float(info["route_std"]))
            else:
                cams = [cam] if cam is not None else [c for d, c in self._cent_keys if d == ds and c is not None]
                scores = np.concatenate([self._sample(ds, c) for c in cams]) @ self._cent[i]
                self._route[key] = (float(scores.mean()), float(scores.std())) if len(scores) else (0.0, 1.0)
        return self._route[key]

    def _sample(self, ds: str, cam: str) -> np.ndarray:
        """The block's local sample, else (no local index) its frames."""
        block = self._local_block(ds, cam)
        if block is not None:
            return np.asarray(block.vectors, np.float32)
        segs = self._all_segments().get((ds, cam), [])
        return np.concatenate([np.asarray(s.vectors, np.float32) for s in segs]) if segs else np.zeros((0, self.dim), np.float32)

    def centres(self, ds: str, cam: str) -> np.ndarray:
        """The block's routing centres: written by the index stage beside its sample, else k-means of
        the sample now (a memory built before they existed, or one over in-process arrays)."""
        if (ds, cam) not in self._centres:
            info = self._index_stats.get(ds, {}).get(cam, {})
            if "centres" in info:
                c = np.load(self._lake() / info["centres"])
            else:
                c = subcentroids(self._sample(ds, cam), seed=0)
            self._centres[(ds, cam)] = np.asarray(c, np.float32)
        return self._centres[(ds, cam)]

    def _centre_scores(self, q: np.ndarray, idx: list[int], camera: Optional[str]) -> np.ndarray:
        if camera not in self._centre_matrix:
            mats, owner = [], []
            for j, i in enumerate(idx):
                ds, cam = self._cent_keys[i]
                cams = (
                    [cam]
                    if cam is not None
                    else [cam_name for d, cam_name in self._cent_keys if d == ds and cam_name is not None]
                )
                for cam_name in cams:
                    centres = self.centres(ds, cam_name)
                    mats.append(centres)
                    owner += [j] * len(centres)
            owner = np.asarray(owner, np.int64)  # ascending: each dataset's centres are one run of rows
            starts = np.searchsorted(owner, np.arange(len(idx)))
            self._centre_matrix[camera] = (np.concatenate(mats) if mats else np.zeros((0, self.dim), np.float32), starts)
        mat, starts = self._centre_matrix[camera]
        return np.maximum.reduceat(mat @ q, starts) if len(mat) else np.full(len(idx), -np.inf)

    def top_datasets(self, q: np.ndarray, m: int, camera: Optional[str], router: str = DEFAULT_ROUTER) -> list[str]:
        if router not in ROUTERS:
            raise RTCacheError(f"unknown router {router!r} ({', '.join(ROUTERS)})")
        idx = [i for i, (_, c) in enumerate(self._cent_keys) if c == camera]
        if router == "subcentroid":
            scores = self._centre_scores(q, idx, camera)
        else:
            scores = self._cent[idx] @ q
        if router == "calibrated":
            stats = np.asarray([self.route_stats(i) for i in idx], np.float64).reshape(-1, 2)
            scores = (scores - stats[:, 0]) / np.maximum(stats[:, 1], ROUTE_MIN_STD)
        order = np.argsort(-scores, kind="stable")[:m]
        return [self._cent_keys[idx[i]][0] for i in order]

    # --- search --------------------------------------------------------------------------------
    def check_camera(self, camera: Optional[str]) -> None:
        if camera is not None and camera not in self.cameras:
            raise RTCacheError(f"unknown camera role {camera!r} (this memory has: {', '.join(self.cameras)})")

    def check_weights(self, weights_hash: str, where: Sequence[str] = ()) -> None:
        """The encoder's weights are the ones this memory's embeddings were made with."""
        art = self.version.artifacts.embeddings.get(self.encoder)
        if art is not None and art.weights_hash != weights_hash:
            raise RTCacheError(
                f"encoder {self.encoder!r} loaded from {', '.join(where) or 'its default location'} has weights "
                f"{weights_hash[:12]}, but {self.version.id}'s embeddings were made with {art.weights_hash[:12]}: "
                f"pass --model-dir with those weights"
            )

    def check_query(self, vector: np.ndarray, camera: Optional[str]) -> np.ndarray:
        flat = np.asarray(vector, dtype=np.float32).reshape(-1)
        if flat.shape[0] != self.dim:
            raise RTCacheError(f"query vector has {flat.shape[0]} dimensions; encoder {self.encoder!r} gives {self.dim}")
        self.check_camera(camera)
        return _unit(flat)

    def _keys(self, datasets: Optional[list[str]], camera: Optional[str]) -> list[tuple[str, str]]:
        """The (dataset, camera) blocks to search: those of `datasets` in its (the router's) order."""
        keys = [k for k in self._cent_keys if k[1] is not None and (camera is None or k[1] == camera)]
        if datasets is None:
            return keys
        rank = {ds: i for i, ds in enumerate(datasets)}
        return sorted((k for k in keys if k[0] in rank), key=lambda k: rank[k[0]])

    def _knn_local(self, blocks: list[Block], q: np.ndarray, k: int) -> list[Neighbour]:
        parts = []
        for block in blocks:
            if len(block.steps):
                scores = block.vectors @ q
                rows = np.argpartition(-scores, k - 1)[:k] if len(scores) > k else np.arange(len(scores))
                parts.append(
                    (
                        scores[rows],
                        rows,
                        block.dataset,
                        block.camera,
                        lambda r, block=block: (_take(block.episodes, r), np.asarray(block.steps)[r].tolist()),
                    )
                )
        return _pool(parts, k)

    def _knn_segments(self, keys: list[tuple[str, str]], q: np.ndarray, k: int, ann: bool) -> tuple[list[Neighbour], int]:
        """The k best over the segments of `keys` (the router's order). Through the graphs (`ann`),
        the first dataset's segments are searched in full; every other segment is probed first
        (Segment.best_score: its nearest IVF list, ~0.2-0.4 ms in a 474k-row segment whose nearest list is
        a dense one, against ~3 ms for its full search) and skipped when its best is below the k-th
        score already found: nothing it holds could enter the result, up to the
        probe's own error, which recall@k against exact measures (bench/retrieval.py). Routed
        datasets rarely all hold neighbours, so most queries make one full search instead of m.
        Returns the neighbours and the rows scored by their estimates past `cold_wait_ms`."""
        segments = self._all_segments()
        # split over faiss's threads only while they still spin, and never while the warmer reads:
        # it runs on the core no query thread wants (lake/warm.py `idle_cpu`), so a split would leave
        # it none (the 1M bench's first pass: 0.40-0.53 GB warmed splitting, 1.39-1.58 GB not)
        warming = self.warmer is not None and not self.warmer.finished
        awake = not warming and time.monotonic() - self._last_knn < SPLIT_WITHIN_S
        wait = None if self.cold_wait_ms is None else self.cold_wait_ms / 1e3
        with query_threads(0 if awake else 1), query_wait(wait) as budget:
            found = self._knn_of(segments, keys, q, k, ann)
        self._last_knn = time.monotonic()
        return found, (budget.late_rows if budget else 0)

    def _knn_of(self, segments, keys: list[tuple[str, str]], q: np.ndarray, k: int, ann: bool) -> list[Neighbour]:
        todo = [(ds, cam, seg) for ds, cam in keys for seg in segments.get((ds, cam), []) if len(seg)]
        first, q = keys[0][0] if keys else None, Query.of(q)  # its forms made once for every segment
        probe = ann and self.probe_segments
        bounds = [seg.best_score(q) if probe and ds != first else float("inf") for ds, _, seg in todo]
        parts, found = [], np.zeros(0, np.float32)
        for i in np.argsort(-np.asarray(bounds), kind="stable"):
            ds, cam, seg = todo[i]
            if bounds[i] < _kth_best(found, k):
                continue
            scores, rows = seg.search(q, k) if ann else seg.exact(q, k)
            found = np.concatenate([found, np.asarray(scores, np.float32)])
            parts.append((scores, rows, ds, cam, lambda r, seg=seg: (_take(seg.ids()[0], r), seg.ids()[1][r].tolist())))
        return _pool(parts, k)

    def calibration(self, ds: str, cam: str) -> Optional[np.ndarray]:
        """The partition's sorted calibration scores over all its segments (None when one lacks
        them), read once and kept: a few KB a partition."""
        if (ds, cam) not in self._calibrations:
            segs = self._all_segments().get((ds, cam), [])
            parts = [seg.calibration for seg in segs]
            self._calibrations[(ds, cam)] = None if not segs or any(p is None for p in parts) else np.sort(np.concatenate(parts))
        return self._calibrations[(ds, cam)]

    def partition_best(self, vector: np.ndarray, ds: str, cam: str) -> float:
        """The best score of `vector` among all frames of (ds, cam): a small segment scanned exactly,
        a large one by its probe (a lower bound, close to the best)."""
        q = Query.of(_unit(np.asarray(vector, np.float32).reshape(-1)))
        best = float("-inf")
        for seg in self._all_segments().get((ds, cam), []):
            if len(seg) == 0:
                continue
            probe = seg.best_score(q)
            best = max(best, float(seg.exact(q, 1)[0].max()) if probe == float("inf") else probe)
        return best

    @one_blas_thread()  # lake/threads.py: spinning BLAS workers would take the cores faiss's scan splits over
    def search(
        self,
        vector: np.ndarray,
        k: int = SEARCH_K,
        m: int = SEARCH_M,
        mode: str = SEARCH_MODE,
        camera: Optional[str] = None,
        qdrant=None,
        router: str = DEFAULT_ROUTER,
    ) -> tuple[list[Neighbour], dict[str, float]]:
        if mode not in MODES:
            raise RTCacheError(f"unknown mode {mode!r} ({', '.join(MODES)})")
        q = self.check_query(vector, camera)
        timing: dict[str, float] = {}
        started = time.perf_counter()
        datasets = None
        if mode in ("hierarchical", "filtered"):
            datasets = self.top_datasets(q, m, camera, router)
            timing["centroids"] = (time.perf_counter() - started) * 1e3
            started = time.perf_counter()
        if mode == "hierarchical":
            if self._index is None and not self._synthetic:
                raise RTCacheError(f"memory {self.version.id} has no local indexes for {self.encoder!r}: run `rtcache index`")
            blocks = [b for b in (self._local_block(*key) for key in self._keys(datasets, camera)) if b is not None]
            result = self._knn_local(blocks, q, k)
            timing["local_knn"] = (time.perf_counter() - started) * 1e3
        elif qdrant is not None:
            store, name = qdrant
            hits = store.search(name, q, k, datasets=datasets, camera=camera)
            result = [Neighbour(s, p["dataset"], p["episode_id"], int(p["step_id"]), p["camera"]) for s, p in hits]
            timing["qdrant_knn"] = (time.perf_counter() - started) * 1e3
        else:
            result, late = self._knn_segments(self._keys(datasets, camera), q, k, ann=(mode == "filtered"))
            timing["knn"] = (time.perf_counter() - started) * 1e3
            if self.cold_wait_ms is not None:
                timing["late_rows"] = float(late)
        return result, timing


def _centroid_rows(root: str, version, index: Optional[IndexArtifact]) -> list[dict]:
    """The index stage's centroid rows of `version` (none before it ran)."""
    import pyarrow.parquet as pq

    from lake.files import lake_dir

    outputs = set(index.outputs) if index else set()
    lake = lake_dir(root)
    rows: list[dict] = []
    for entry in version.files("centroids"):
        if entry.path in outputs:
            rows += pq.read_table(lake / entry.path).to_pylist()
    return rows


def _kth_best(scores: np.ndarray, k: int) -> float:
    """The k-th best of `scores`; -inf while there are fewer than k (nothing is below the floor yet)."""
    if len(scores) < k or k <= 0:
        return float("-inf")
    return float(np.partition(scores, len(scores) - k)[len(scores) - k])


def _take(episodes, rows: np.ndarray) -> list[str]:
    """The episode ids of `rows` from a segment's `EpisodeIds` or a block's list."""
    return episodes.take(rows) if hasattr(episodes, "take") else [episodes[i] for i in rows.tolist()]


def _pool(parts: list, k: int) -> list[Neighbour]:
    """The k best of every part's (scores, rows, dataset, camera, ids_of_rows) candidates, ties broken
    by (dataset, camera, episode, step): deterministic. Only candidates at or above the k-th best
    score become Python objects (a pool of m x k is mostly discarded); `ids_of_rows` maps an array
    of rows to (episode ids, step ids) lists at once."""
    if not parts:
        return []
    floor = _kth_best(np.concatenate([p[0] for p in parts]), k)
    cands = []
    for scores, rows, ds, cam, ids_of in parts:
        hit = np.flatnonzero(scores >= floor)
        episodes, steps = ids_of(np.asarray(rows)[hit])
        cands += [(score, ds, cam, ep, step) for score, ep, step in zip(np.asarray(scores)[hit].tolist(), episodes, steps)]
    cands.sort(key=lambda c: (-c[0], c[1], c[2], c[3], c[4]))
    return [Neighbour(sc, ds, episode_id, step_id, cam) for sc, ds, cam, episode_id, step_id in cands[:k]]
