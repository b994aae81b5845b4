"""Centroids (paper eq. 2) and sampled local indexes (paper Stage 2) from the lake's embeddings.

    embeddings files | ReadEmbeddings -+-> per (dataset, camera) and per dataset: CombinePerKey(mean)
                                       \\-> sample: bottom-k by seeded hash (random) or k-means + even
                                           draw per cluster (cluster)

Samples are per (dataset, camera), so each holds frames of one viewpoint. Random sampling keeps, the S frames with the smallest seeded hash priority: a uniform
sample without replacement that stays uniform when frames are appended later (new frames enter only
if their priority is among the S smallest), and is reproducible by seed."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import apache_beam as beam
import numpy as np

from transforms.lakeio import TableRows, WriteLakePartitionsFn, run_to_staging
from warehouse.lake import FileEntry

ALL_CAMERAS = None  # camera value of dataset-wide centroids and samples


@dataclass(frozen=True)
class IndexParams:
    encoder: str
    sample_size: int
    sampling: str  # random | cluster
    seed: int
    clusters: int = 16

    def key(self) -> str:
        return f"{self.encoder}|S{self.sample_size}|{self.sampling}|seed{self.seed}|k{self.clusters}"


@dataclass(frozen=True)
class EmbeddingsTask:
    dataset: str
    path: str


def priority(seed: int, dataset: str, camera: Optional[str], episode_id: str, step_id: int, frame_camera: str) -> float:
    """A seeded, uniform [0, 1) priority per frame and sampling scope."""
    h = hashlib.blake2b(f"{seed}|{dataset}|{camera}|{episode_id}|{step_id}|{frame_camera}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "big") / 2**64


class ReadEmbeddingsFn(beam.DoFn):
    def process(self, task: EmbeddingsTask):
        import pyarrow.parquet as pq

        pf = pq.ParquetFile(task.path)
        for batch in pf.iter_batches(batch_size=1024, columns=["dataset", "episode_id", "step_id", "camera", "vector"]):
            vec = batch.column("vector")
            dim = len(vec[0]) if len(vec) else 0
            values = vec.values.to_numpy(zero_copy_only=False).reshape(-1, dim) if dim else np.zeros((0, 0), np.float16)
            d = batch.select(["dataset", "episode_id", "step_id", "camera"]).to_pydict()
            for i, (ds, ep, st, cam) in enumerate(zip(d["dataset"], d["episode_id"], d["step_id"], d["camera"])):
                yield ds, ep, int(st), cam, values[i]


class MeanCombineFn(beam.CombineFn):
    """Exact mean in float64: (sum, count) accumulators merge associatively."""

    def create_accumulator(self):
        return None, 0

    def add_input(self, acc, v):
        s, n = acc
        v = np.asarray(v, dtype=np.float64)
        return (v.copy() if s is None else s + v), n + 1

    def merge_accumulators(self, accs):
        s, n = None, 0
        for a_s, a_n in accs:
            if a_s is not None:
                s = a_s.copy() if s is None else s + a_s
            n += a_n
        return s, n

    def extract_output(self, acc):
        s, n = acc
        return (s / n if n else None), n


def _scopes(item):
    ds, ep, st, cam, vec = item
    return [((ds, cam), item), ((ds, ALL_CAMERAS), item)]


def _centroid_rows(kv, encoder: str) -> TableRows:
    (ds, cam), (mean, n) = kv
    return TableRows("centroids", ds, f"{encoder}|centroids", f"{cam}", {
        "dataset": [ds], "camera": [cam], "encoder": [encoder], "count": [n], "vector": [mean.tolist()]})


def _with_priority(kv, seed: int):
    (ds, scope), (d, ep, st, cam, vec) = kv
    return (ds, scope), (priority(seed, ds, scope, ep, st, cam), ep, st, cam, vec)


def _sample_rows(kv, encoder: str, params_key: str) -> list[TableRows]:
    (ds, scope), items = kv
    rows = []
    for prio, ep, st, cam, vec in items:
        rows.append(TableRows("local_index", ds, f"{params_key}|{scope}", f"{scope}|{prio:.17f}|{ep}|{st}|{cam}", {
            "dataset": [ds], "camera": [scope], "encoder": [encoder], "episode_id": [ep], "step_id": [st],
            "priority": [prio], "vector": [vec]}))
    return rows


def cluster_sample(items: list, sample_size: int, clusters: int, seed: int) -> list:
    """k-means (seeded, k-means++) on the items' vectors, then an even draw per cluster (lowest
    priorities first); quota a small cluster cannot fill goes to the others, so every cluster is
    touched and the sample has min(S, n) items."""
    from scipy.cluster.vq import kmeans2

    items = sorted(items, key=lambda x: x[:3])
    n = len(items)
    if n <= sample_size:
        return items
    k = max(1, min(clusters, sample_size, n))
    data = np.stack([np.asarray(x[4], dtype=np.float32) for x in items])
    _, labels = kmeans2(data, k, seed=np.random.default_rng(seed), minit="++", iter=20)
    members = [sorted((items[i] for i in np.flatnonzero(labels == c)), key=lambda x: x[0]) for c in range(k)]
    members = [m for m in members if m]
    chosen: list = []
    cursor = [0] * len(members)
    while len(chosen) < sample_size:
        progressed = False
        for c, m in enumerate(members):  # round-robin: an even draw, capped by each cluster's size
            if cursor[c] < len(m) and len(chosen) < sample_size:
                chosen.append(m[cursor[c]])
                cursor[c] += 1
                progressed = True
        if not progressed:
            break
    return chosen


class BuildIndex(beam.PTransform):
    """Composite: embeddings files -> staged centroids and local-index files."""

    def __init__(self, params: IndexParams, lake: str, staging_subdir: str):
        super().__init__()
        self._p = params
        self._lake = lake
        self._subdir = staging_subdir

    def expand(self, tasks):
        p = self._p
        frames = tasks | "ReadEmbeddings" >> beam.ParDo(ReadEmbeddingsFn())
        centroids = (
            frames
            | "ByScope" >> beam.FlatMap(_scopes)
            | "VectorsByScope" >> beam.Map(lambda kv: (kv[0], kv[1][4]))
            | "Mean" >> beam.CombinePerKey(MeanCombineFn())
            | "CentroidRows" >> beam.Map(_centroid_rows, p.encoder)
        )
        prioritised = (
            frames
            | "ByCamera" >> beam.Map(lambda item: ((item[0], item[3]), item))
            | "Priority" >> beam.Map(_with_priority, p.seed)
        )
        if p.sampling == "random":
            sampled = prioritised | "BottomK" >> beam.combiners.Top.SmallestPerKey(p.sample_size, key=lambda x: x[:4])
        else:
            sampled = (
                prioritised
                | "GroupScope" >> beam.GroupByKey()
                | "ClusterDraw" >> beam.Map(lambda kv: (kv[0], cluster_sample(list(kv[1]), p.sample_size, p.clusters, p.seed)))
            )
        samples = sampled | "SampleRows" >> beam.FlatMap(_sample_rows, p.encoder, p.key())
        return (
            (centroids, samples)
            | "MergeIndexRows" >> beam.Flatten()
            | "WriteLakePartitions" >> beam.ParDo(WriteLakePartitionsFn(self._lake, self._subdir))
        )


def run_index_pipeline(
    tasks: Sequence[EmbeddingsTask], params: IndexParams, lake: str, staging_subdir: str,
    pipeline_args: Sequence[str] = (), pipeline: Optional[beam.Pipeline] = None,
) -> list[FileEntry]:
    return run_to_staging(lake, staging_subdir, "BuildIndex", tasks, BuildIndex(params, lake, staging_subdir),
                          pipeline_args, pipeline)


def routing_stats(sample: np.ndarray, centroid: np.ndarray) -> dict[str, float]:
    """The mean and spread of a dataset's own frames' cosine to its centroid (measured on its sample).

    The runtime's calibrated router scores a dataset by how typical the query is of it,
    (cos(q, c) - mean) / spread, instead of cos(q, c) alone: a diverse dataset (many scenes, objects,
    distances) has a short mean vector that no single frame resembles, so the plain centroid cosine
    ranks it below tighter, unrelated datasets even for a query that is one of its own frames."""
    x = np.asarray(sample, np.float64)
    x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    c = np.asarray(centroid, np.float64)
    c = c / max(float(np.linalg.norm(c)), 1e-12)
    s = x @ c
    return {"route_mean": round(float(s.mean()), 6) if len(s) else 0.0, "route_std": round(float(s.std()), 6) if len(s) else 0.0}


def write_mmap_sidecars(lake: str | Path, version_files: Sequence[FileEntry], params: IndexParams) -> dict[str, Any]:
    """Per (dataset, camera) sample: a float16 .npy of vectors (memory-mappable by the runtime) and its
    ids beside it, ordered by priority, plus the routing statistics of the sample against the
    centroid when the files hold it. Returns {dataset: {camera: {vectors, ids, rows, dim, route_*}}};
    the dataset-wide routing statistics (all cameras' samples against the dataset centroid) are
    under the key "_dataset"."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    lake = Path(lake)
    out: dict[str, Any] = {}
    files = [f for f in version_files if f.table == "local_index"]
    tables = [pq.read_table(lake / f.path) for f in files]
    if not tables:
        return out
    t = pa.concat_tables(tables)
    centroids: dict[tuple[str, Optional[str]], np.ndarray] = {}
    for f in version_files:
        if f.table == "centroids":
            for r in pq.read_table(lake / f.path, columns=["dataset", "camera", "vector"]).to_pylist():
                centroids[(r["dataset"], r["camera"])] = np.asarray(r["vector"], np.float64)
    for ds in sorted(set(t.column("dataset").to_pylist())):
        # named by the sample's own files: a later build or append writes new sidecars, never
        # rewriting those an older (pinned) version points at
        mine = sorted(f.path for f in files if f.dataset == ds)
        tag = hashlib.sha1((params.key() + "|" + "|".join(mine)).encode()).hexdigest()[:12]
        sub_ds = t.filter(pc.equal(t["dataset"], ds))
        samples = []
        for cam in sorted(set(sub_ds.column("camera").to_pylist())):
            sub = sub_ds.filter(pc.equal(sub_ds["camera"], cam)).sort_by([("priority", "ascending"), ("episode_id", "ascending"), ("step_id", "ascending")])
            vec = sub.column("vector").combine_chunks()
            dim = len(vec[0]) if len(vec) else 0
            arr = vec.values.to_numpy(zero_copy_only=False).reshape(-1, dim).astype(np.float16)
            base = f"data/index_mmap/{params.encoder.replace(':', '_')}/dataset={ds}/{cam}-{tag}"
            (lake / base).parent.mkdir(parents=True, exist_ok=True)
            np.save(lake / f"{base}.npy", arr)
            pq.write_table(sub.select(["episode_id", "step_id"]), lake / f"{base}.ids.parquet")
            info = {"vectors": f"{base}.npy", "ids": f"{base}.ids.parquet", "rows": int(arr.shape[0]), "dim": dim}
            if (ds, cam) in centroids:
                info.update(routing_stats(arr, centroids[(ds, cam)]))
            out.setdefault(ds, {})[cam] = info
            samples.append(arr)
        if (ds, None) in centroids:
            out[ds]["_dataset"] = routing_stats(np.concatenate(samples), centroids[(ds, None)])
    return out
