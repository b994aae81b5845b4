"""Seeded sampling of the local indexes and the memory-mappable sample files the runtime opens:
pure numpy/pyarrow (no Beam), shared by the index pipeline, the append's fold and the benches."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from lake.ann import subcentroids
from lake.files import FileEntry
from schemas.names import check_name, inside
from transforms.tasks import IndexParams

ALL_CAMERAS = None  # camera value of dataset-wide centroids and samples


def priority(seed: int, dataset: str, camera: Optional[str], episode_id: str, step_id: int, frame_camera: str) -> float:
    """A seeded, uniform [0, 1) priority per frame and sampling scope."""
    h = hashlib.blake2b(f"{seed}|{dataset}|{camera}|{episode_id}|{step_id}|{frame_camera}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "big") / 2**64


def routing_stats(sample: np.ndarray, centroid: np.ndarray) -> dict[str, float]:
    """The mean and spread of a dataset's own frames' cosine to its centroid (measured on its sample).

    The runtime's calibrated router scores a dataset by how typical the query is of it,
    (cos(q, c) - mean) / spread, instead of cos(q, c) alone: a diverse dataset (many scenes, objects,
    distances) has a short mean vector that no single frame resembles, so the plain centroid cosine
    ranks it below tighter, unrelated datasets even for a query that is one of its own frames."""
    x = np.asarray(sample, np.float64)
    x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    unit_centroid = np.asarray(centroid, np.float64)
    unit_centroid = unit_centroid / max(float(np.linalg.norm(unit_centroid)), 1e-12)
    scores = x @ unit_centroid
    return {
        "route_mean": round(float(scores.mean()), 6) if len(scores) else 0.0,
        "route_std": round(float(scores.std()), 6) if len(scores) else 0.0,
    }


def _sample_runs(lake: Path, paths: Sequence[str], camera: str, sample) -> Optional[list[list]]:
    """[[path, byte offset, rows]] of the one local-index file holding `camera`'s sample rows in the
    sidecar's order, contiguous and laid out in place (lake/vectors.py), so the runtime maps them
    there; None when no file is (the sidecar then keeps its own .npy)."""
    import pyarrow.parquet as pq

    from lake.ann import mapped_blocks

    for rel in paths:
        cams = pq.read_table(lake / rel, columns=["camera"]).column("camera").to_pylist()
        if camera not in cams:
            continue
        blocks = mapped_blocks(lake, [rel]) if set(cams) == {camera} else None
        if blocks is None or len(cams) != sample.num_rows:
            return None
        _, eps, steps, runs = blocks[camera]
        same = eps == sample.column("episode_id").to_pylist() and np.array_equal(steps, sample.column("step_id").to_numpy())
        return [[r.path, r.offset, r.rows] for r in runs] if same else None
    return None


def write_mmap_sidecars(lake: str | Path, version_files: Sequence[FileEntry], params: IndexParams) -> dict[str, Any]:
    """Per (dataset, camera) sample: where its vectors lie in the local-index file (`runs`, mapped in
    place by the runtime; a float16 .npy copy when that file is not laid out so) and its ids beside
    it, ordered by priority, plus the routing statistics of the sample against the
    centroid when the files hold it, and the sample's k-means centres (the sub-centroid router's).
    Returns {dataset: {camera: {runs or vectors, ids, centres, rows, dim, route_*}}};
    the dataset-wide routing statistics (all cameras' samples against the dataset centroid) are
    under the key "_dataset"."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    lake = Path(lake)
    out: dict[str, Any] = {}
    files = [entry for entry in version_files if entry.table == "local_index"]
    tables = [pq.read_table(lake / entry.path) for entry in files]
    if not tables:
        return out
    t = pa.concat_tables(tables)
    centroids: dict[tuple[str, Optional[str]], np.ndarray] = {}
    for entry in version_files:
        if entry.table == "centroids":
            for row in pq.read_table(lake / entry.path, columns=["dataset", "camera", "vector"]).to_pylist():
                centroids[(row["dataset"], row["camera"])] = np.asarray(row["vector"], np.float64)
    for ds in sorted(set(t.column("dataset").to_pylist())):
        # named by the sample's own files: a later build or append writes new sidecars, never
        # rewriting those an older (pinned) version points at
        mine = sorted(entry.path for entry in files if entry.dataset == ds)
        tag = hashlib.sha1((params.key() + "|" + "|".join(mine)).encode()).hexdigest()[:12]
        sub_ds = t.filter(pc.equal(t["dataset"], ds))
        samples = []
        for cam in sorted(set(sub_ds.column("camera").to_pylist())):
            sub = sub_ds.filter(pc.equal(sub_ds["camera"], cam)).sort_by(
                [("priority", "ascending"), ("episode_id", "ascending"), ("step_id", "ascending")]
            )
            vec = sub.column("vector").combine_chunks()
            dim = len(vec[0]) if len(vec) else 0
            arr = vec.values.to_numpy(zero_copy_only=False).reshape(-1, dim).astype(np.float16)
            base = f"data/index_mmap/{check_name('encoder', params.encoder)}/dataset={check_name('dataset', ds)}/{check_name('camera', cam)}-{tag}"
            inside(lake, base).parent.mkdir(parents=True, exist_ok=True)
            runs = _sample_runs(lake, [e.path for e in files if e.dataset == ds], cam, sub)
            if runs is None:  # the sample's file is not laid out in place (an older lake, a fold): a copy
                np.save(lake / f"{base}.npy", arr)
            pq.write_table(sub.select(["episode_id", "step_id"]), lake / f"{base}.ids.parquet")
            np.save(lake / f"{base}.centres.npy", subcentroids(arr, params.seed))
            info = {
                **({"runs": runs} if runs is not None else {"vectors": f"{base}.npy"}),
                "ids": f"{base}.ids.parquet",
                "centres": f"{base}.centres.npy",
                "rows": int(arr.shape[0]),
                "dim": dim,
            }
            if (ds, cam) in centroids:
                info.update(routing_stats(arr, centroids[(ds, cam)]))
            out.setdefault(ds, {})[cam] = info
            samples.append(arr)
        if (ds, None) in centroids:
            out[ds]["_dataset"] = routing_stats(np.concatenate(samples), centroids[(ds, None)])
    return out
