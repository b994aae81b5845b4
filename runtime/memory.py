"""The memory as the runtime sees it: centroids, sampled local indexes and all embeddings of one
encoder in one lake version, searched three ways.

- `hierarchical` (the paper's Stage 2-3): route to the top m datasets by their centroids -> k-NN in
  each one's sampled local index -> pool -> top K.
- `filtered`: top m datasets by centroid, then k-NN over all their frames (here, or Qdrant with a
  dataset filter), so no recall is lost to sampling.
- `exact`: brute force over everything; the ground truth.
Camera-consistent by default: only frames (and centroids) of the query's camera role.

Routing (the first stage of `hierarchical` and `filtered`): `centroid` ranks datasets by cos(q, c), the
paper's eq. 3; `calibrated` (the default) by (cos(q, c) - mean) / spread, where mean and spread are
those of the dataset's own frames' cosine to c, measured on its sample when the index is built. A
diverse dataset's centroid is short and resembles none of its frames: by plain cosine a query that
is one of its frames can rank it below tighter, unrelated datasets."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from schemas.errors import RTCacheError

MODES = ("hierarchical", "filtered", "exact")
ROUTERS = ("calibrated", "centroid")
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


class IVF:
    """Inverted-file index over one block: k-means lists (fitted on a seeded subsample), searched by
    probing the lists nearest the query. Used by `filtered` for blocks too large to scan per query.

    Building reorders the block's rows by list (ids move with their vectors), so each list is a
    contiguous slice and a probe reads views, never copies."""

    def __init__(self, block: "Block", nlist: int, seed: int = 0, fit_rows: int = 20000, iters: int = 8):
        rng = np.random.default_rng(seed)
        v = block.vectors
        fit = v[np.sort(rng.choice(len(v), min(fit_rows, len(v)), replace=False))]
        self.centroids = spherical_kmeans(fit, nlist, rng, iters)
        assign = np.empty(len(v), np.int64)
        for i in range(0, len(v), 8192):  # chunked assignment keeps memory flat
            assign[i : i + 8192] = np.argmax(v[i : i + 8192] @ self.centroids.T, axis=1)
        order = np.argsort(assign, kind="stable")
        block.vectors = np.ascontiguousarray(v[order])
        block.episodes = [block.episodes[i] for i in order]
        block.steps = np.asarray(block.steps)[order]
        self.block = block
        self.offsets = np.searchsorted(assign[order], np.arange(len(self.centroids) + 1))

    def candidates(self, q: np.ndarray, nprobe: int) -> tuple[np.ndarray, np.ndarray]:
        """(scores, block row indices) of the rows in the nprobe lists nearest q."""
        lists = np.argpartition(-(self.centroids @ q), min(nprobe, len(self.centroids) - 1))[:nprobe]
        scores, rows = [], []
        for c in lists:
            a, b = self.offsets[c], self.offsets[c + 1]
            if b > a:
                scores.append(self.block.vectors[a:b] @ q)
                rows.append(np.arange(a, b))
        if not scores:
            return np.zeros(0, np.float32), np.zeros(0, np.int64)
        return np.concatenate(scores), np.concatenate(rows)


def spherical_kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iters: int = 8) -> np.ndarray:
    """k-means on unit vectors by cosine (assignment is one BLAS matmul per iteration); seeded."""
    k = min(k, len(x))
    cents = x[rng.choice(len(x), k, replace=False)].copy()
    for _ in range(iters):
        assign = np.argmax(x @ cents.T, axis=1)
        sums = np.zeros_like(cents)
        np.add.at(sums, assign, x)
        empty = np.bincount(assign, minlength=k) == 0
        sums[empty] = x[rng.choice(len(x), int(empty.sum()), replace=False)]
        cents = _unit(sums)
    return cents


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float32)
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


class Memory:
    ivf_min_rows = 20000  # blocks at least this large are searched through an IVF in `filtered` mode
    ivf_nprobe = 16

    def __init__(self, root: str, encoder: str, version: Optional[str] = None):
        from catalog.versions import get_version, require_readable

        self.root = root
        self.encoder = encoder
        self.version = require_readable(get_version(root, version))
        emb = self.version.artifacts.get("embeddings", {}).get(encoder)
        if not emb:
            raise RTCacheError(f"memory {self.version.id} has no embeddings for encoder {encoder!r}: run `rtcache embed`")
        self.dim = int(emb["dim"])
        self._index = self.version.artifacts.get("index", {}).get(encoder)
        self._full: dict[tuple[str, str], Block] = {}
        self._local: dict[tuple[str, str], Block] = {}
        self._ivf: dict[tuple[str, str], IVF] = {}
        self._route: dict[tuple[str, Optional[str]], tuple[float, float]] = {}
        self._load_centroids()

    @classmethod
    def from_blocks(cls, encoder: str, full: list[Block], local: list[Block], version_id: str = "in-memory") -> "Memory":
        """A memory over in-process arrays (benchmarks, synthetic memories): same search code."""
        from types import SimpleNamespace

        self = cls.__new__(cls)
        self.root, self.encoder = None, encoder
        self.version = SimpleNamespace(id=version_id)
        self.dim = full[0].vectors.shape[1]
        self._index = {"synthetic": True}
        self._full = {(b.dataset, b.camera): b for b in full}
        self._all_loaded = True
        self._local = {(b.dataset, b.camera): b for b in local}
        self._ivf = {}
        self._route = {}
        rows = []
        for ds in sorted({b.dataset for b in full}):
            blocks = [b for b in full if b.dataset == ds]
            for b in blocks:
                rows.append({"dataset": ds, "camera": b.camera, "count": len(b.steps), "vector": b.vectors.mean(0)})
            allv = np.concatenate([b.vectors for b in blocks])
            rows.append({"dataset": ds, "camera": None, "count": len(allv), "vector": allv.mean(0)})
        self.cameras = sorted({r["camera"] for r in rows if r["camera"] is not None})
        self._cent_keys = [(r["dataset"], r["camera"]) for r in rows]
        self._cent = _unit(np.asarray([r["vector"] for r in rows], dtype=np.float64))
        return self

    # --- loading -------------------------------------------------------------------------------
    def _load_centroids(self) -> None:
        import pyarrow.parquet as pq

        from warehouse.lake import lake_dir

        outputs = set(self._index.get("outputs", [])) if self._index else set()
        rows = []
        for f in self.version.files("centroids"):
            if f.path in outputs:
                rows += pq.read_table(lake_dir(self.root) / f.path).to_pylist()
        if not rows:  # no index yet: centroids computed from the embeddings themselves
            rows = self._centroids_from_embeddings()
        self.cameras = sorted({r["camera"] for r in rows if r["camera"] is not None})
        self._cent_keys = [(r["dataset"], r["camera"]) for r in rows]
        self._cent = _unit(np.asarray([r["vector"] for r in rows], dtype=np.float64)) if rows else np.zeros((0, self.dim), np.float32)
        if not rows:
            raise RTCacheError(f"memory {self.version.id} is empty for encoder {self.encoder!r}")

    def _centroids_from_embeddings(self) -> list[dict]:
        rows = []
        for ds in sorted({f.dataset for f in self.version.files("embeddings")}):
            blocks = [b for (d, _), b in self._all_full_blocks().items() if d == ds]
            for b in blocks:
                rows.append({"dataset": ds, "camera": b.camera, "count": len(b.steps), "vector": b.vectors.mean(0)})
            allv = np.concatenate([b.vectors for b in blocks])
            rows.append({"dataset": ds, "camera": None, "count": len(allv), "vector": allv.mean(0)})
        return rows

    def _all_full_blocks(self) -> dict[tuple[str, str], Block]:
        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        from warehouse.lake import lake_dir

        if getattr(self, "_all_loaded", False):
            return self._full
        outputs = set(self.version.artifacts["embeddings"][self.encoder].get("outputs", []))
        tables = [pq.read_table(lake_dir(self.root) / f.path) for f in self.version.files("embeddings") if f.path in outputs]
        if tables:
            t = pa.concat_tables(tables)
            for ds in sorted(set(t.column("dataset").to_pylist())):
                sub = t.filter(pc.equal(t["dataset"], ds))
                for cam in sorted(set(sub.column("camera").to_pylist())):
                    s = sub.filter(pc.equal(sub["camera"], cam))
                    vec = s.column("vector").combine_chunks()
                    arr = vec.values.to_numpy(zero_copy_only=False).reshape(len(s), -1).astype(np.float32)
                    self._full[(ds, cam)] = Block(ds, cam, s.column("episode_id").to_pylist(),
                                                  np.asarray(s.column("step_id").to_pylist()), _unit(arr))
        self._all_loaded = True
        return self._full

    def _local_block(self, ds: str, cam: str) -> Optional[Block]:
        import pyarrow.parquet as pq

        from warehouse.lake import lake_dir

        if (ds, cam) not in self._local:
            info = (self._index or {}).get("datasets", {}).get(ds, {}).get(cam)
            if not info or "vectors" not in info:
                return None
            vec = np.load(lake_dir(self.root) / info["vectors"], mmap_mode="r")
            ids = pq.read_table(lake_dir(self.root) / info["ids"])
            self._local[(ds, cam)] = Block(ds, cam, ids.column("episode_id").to_pylist(),
                                           np.asarray(ids.column("step_id").to_pylist()), _unit(vec))
        return self._local[(ds, cam)]

    def exclude_datasets(self, datasets: set[str]) -> None:
        """Hide datasets from every search mode (a zero-shot evaluation removes the in-domain data)."""
        keep = [i for i, (d, _) in enumerate(self._cent_keys) if d not in datasets]
        self._cent_keys = [self._cent_keys[i] for i in keep]
        self._cent = self._cent[keep]
        self._full = {k: b for k, b in self._full.items() if k[0] not in datasets}
        self._local = {k: b for k, b in self._local.items() if k[0] not in datasets}
        self.cameras = sorted({c for _, c in self._cent_keys if c is not None})
        if not self._cent_keys:
            raise RTCacheError(f"memory {self.version.id} holds nothing but {', '.join(sorted(datasets))}")

    # --- search --------------------------------------------------------------------------------
    def check_camera(self, camera: Optional[str]) -> None:
        if camera is not None and camera not in self.cameras:
            raise RTCacheError(f"unknown camera role {camera!r} (this memory has: {', '.join(self.cameras)})")

    def check_query(self, vector: np.ndarray, camera: Optional[str]) -> np.ndarray:
        v = np.asarray(vector, dtype=np.float32).reshape(-1)
        if v.shape[0] != self.dim:
            raise RTCacheError(f"query vector has {v.shape[0]} dimensions; encoder {self.encoder!r} gives {self.dim}")
        self.check_camera(camera)
        return _unit(v)

    def route_stats(self, i: int) -> tuple[float, float]:
        """(mean, spread) of centroid `i`'s own frames' cosine to it: from the index artifact, else
        measured now on the dataset's sample (or on all its frames when it has no local index)."""
        key = self._cent_keys[i]
        if key not in self._route:
            ds, cam = key
            info = (self._index or {}).get("datasets", {}).get(ds, {}).get(cam if cam is not None else "_dataset", {})
            if "route_std" in info:
                self._route[key] = (float(info["route_mean"]), float(info["route_std"]))
            else:
                cams = [cam] if cam is not None else [c for d, c in self._cent_keys if d == ds and c is not None]
                blocks = [b for b in (self._local_block(ds, c) for c in cams) if b is not None]
                if not blocks:
                    full = self._all_full_blocks()
                    blocks = [full[(ds, c)] for c in cams if (ds, c) in full]
                s = np.concatenate([b.vectors for b in blocks]) @ self._cent[i] if blocks else np.zeros(1)
                self._route[key] = (float(s.mean()), float(s.std()))
        return self._route[key]

    def top_datasets(self, q: np.ndarray, m: int, camera: Optional[str], router: str = "calibrated") -> list[str]:
        if router not in ROUTERS:
            raise RTCacheError(f"unknown router {router!r} ({', '.join(ROUTERS)})")
        idx = [i for i, (_, c) in enumerate(self._cent_keys) if c == camera]
        scores = self._cent[idx] @ q
        if router == "calibrated":
            stats = np.asarray([self.route_stats(i) for i in idx], np.float64).reshape(-1, 2)
            scores = (scores - stats[:, 0]) / np.maximum(stats[:, 1], ROUTE_MIN_STD)
        order = np.argsort(-scores, kind="stable")[:m]
        return [self._cent_keys[idx[i]][0] for i in order]

    def _blocks(self, datasets: Optional[list[str]], camera: Optional[str], local: bool) -> list[Block]:
        keys = [k for k in self._cent_keys if k[1] is not None and (camera is None or k[1] == camera)
                and (datasets is None or k[0] in datasets)]
        if local:
            return [b for b in (self._local_block(*k) for k in keys) if b is not None]
        full = self._all_full_blocks()
        return [full[k] for k in keys if k in full]

    def ivf(self, b: Block) -> IVF:
        key = (b.dataset, b.camera)
        if key not in self._ivf:
            self._ivf[key] = IVF(b, nlist=max(16, int(np.sqrt(len(b.steps)))))
        return self._ivf[key]

    def build_ivf(self) -> None:
        """Build every large block's IVF now (else each is built on first use)."""
        for b in self._all_full_blocks().values():
            if len(b.steps) >= self.ivf_min_rows:
                self.ivf(b)

    def _knn(self, blocks: list[Block], q: np.ndarray, k: int, use_ivf: bool = False) -> list[Neighbour]:
        cands: list[tuple[float, Block, int]] = []
        for b in blocks:
            if len(b.steps) == 0:
                continue
            if use_ivf and len(b.steps) >= self.ivf_min_rows:
                s, rows = self.ivf(b).candidates(q, self.ivf_nprobe)
            else:
                s, rows = b.vectors @ q, None
            top = np.argpartition(-s, min(k, len(s) - 1))[:k] if len(s) > k else np.arange(len(s))
            cands += [(float(s[i]), b, int(i if rows is None else rows[i])) for i in top]
        cands.sort(key=lambda c: (-c[0], c[1].dataset, c[1].camera, c[1].episodes[c[2]], int(c[1].steps[c[2]])))
        return [Neighbour(sc, b.dataset, b.episodes[i], int(b.steps[i]), b.camera) for sc, b, i in cands[:k]]

    def search(self, vector: np.ndarray, k: int = 50, m: int = 3, mode: str = "hierarchical",
               camera: Optional[str] = None, qdrant=None, router: str = "calibrated") -> tuple[list[Neighbour], dict[str, float]]:
        if mode not in MODES:
            raise RTCacheError(f"unknown mode {mode!r} ({', '.join(MODES)})")
        q = self.check_query(vector, camera)
        timing: dict[str, float] = {}
        t = time.perf_counter()
        datasets = None
        if mode in ("hierarchical", "filtered"):
            datasets = self.top_datasets(q, m, camera, router)
            timing["centroids"] = (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
        if mode == "hierarchical":
            if not self._index:
                raise RTCacheError(f"memory {self.version.id} has no local indexes for {self.encoder!r}: run `rtcache index`")
            result = self._knn(self._blocks(datasets, camera, local=True), q, k)
            timing["local_knn"] = (time.perf_counter() - t) * 1e3
        elif qdrant is not None:
            store, name = qdrant
            hits = store.search(name, q, k, datasets=datasets, camera=camera)
            result = [Neighbour(s, p["dataset"], p["episode_id"], int(p["step_id"]), p["camera"]) for s, p in hits]
            timing["qdrant_knn"] = (time.perf_counter() - t) * 1e3
        else:
            result = self._knn(self._blocks(datasets, camera, local=False), q, k, use_ivf=(mode == "filtered"))
            timing["knn"] = (time.perf_counter() - t) * 1e3
        return result, timing
