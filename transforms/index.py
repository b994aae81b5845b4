"""Centroids (paper eq. 2) and sampled local indexes (paper Stage 2) from the lake's embeddings.

    embeddings files | ReadEmbeddings -+-> per (dataset, camera) and per dataset: CombinePerKey(mean)
                     |                 \\-> sample: bottom-k by seeded hash (random) or k-means + even
                     |                     draw per cluster (cluster)
                     \\-> per dataset: its files -> one ANN segment per camera (lake/ann.py)

Samples are per (dataset, camera), so each holds frames of one viewpoint. Random sampling keeps, the S frames with the smallest seeded hash priority: a uniform
sample without replacement that stays uniform when frames are appended later (new frames enter only
if their priority is among the S smallest), and is reproducible by seed."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import apache_beam as beam
import numpy as np

from lake.ann import AnnParams, staged_entries, write_dataset_segments
from lake.files import FileEntry
from transforms.lakeio import TableRows, WriteLakePartitionsFn, run_to_staging
from transforms.sampling import ALL_CAMERAS, priority, routing_stats, write_mmap_sidecars  # noqa: F401 (re-exported)
from transforms.tasks import EmbeddingsTask, IndexParams


class ReadEmbeddingsFn(beam.DoFn):
    def process(self, task: EmbeddingsTask):
        import pyarrow.parquet as pq

        parquet_file = pq.ParquetFile(task.path)
        for batch in parquet_file.iter_batches(batch_size=1024, columns=["dataset", "episode_id", "step_id", "camera", "vector"]):
            vec = batch.column("vector")
            dim = len(vec[0]) if len(vec) else 0
            values = vec.values.to_numpy(zero_copy_only=False).reshape(-1, dim) if dim else np.zeros((0, 0), np.float16)
            d = batch.select(["dataset", "episode_id", "step_id", "camera"]).to_pydict()
            for i, (ds, episode_id, step_id, cam) in enumerate(zip(d["dataset"], d["episode_id"], d["step_id"], d["camera"])):
                yield ds, episode_id, int(step_id), cam, values[i]


class MeanCombineFn(beam.CombineFn):
    """Exact mean in float64: (sum, count) accumulators merge associatively."""

    def create_accumulator(self):
        return None, 0

    def add_input(self, acc, vector):
        total, n = acc
        vector = np.asarray(vector, dtype=np.float64)
        return (vector.copy() if total is None else total + vector), n + 1

    def merge_accumulators(self, accs):
        total, n = None, 0
        for a_s, a_n in accs:
            if a_s is not None:
                total = a_s.copy() if total is None else total + a_s
            n += a_n
        return total, n

    def extract_output(self, acc):
        total, n = acc
        return (total / n if n else None), n


def _scopes(item):
    ds, episode_id, step_id, cam, vec = item
    return [((ds, cam), item), ((ds, ALL_CAMERAS), item)]


def _centroid_rows(kv, encoder: str) -> TableRows:
    (ds, cam), (mean, n) = kv
    return TableRows(
        "centroids",
        ds,
        f"{encoder}|centroids",
        f"{cam}",
        {"dataset": [ds], "camera": [cam], "encoder": [encoder], "count": [n], "vector": [mean.tolist()]},
    )


def _with_priority(kv, seed: int):
    (ds, scope), (dataset, episode_id, step_id, cam, vec) = kv
    return (ds, scope), (priority(seed, ds, scope, episode_id, step_id, cam), episode_id, step_id, cam, vec)


def _sample_rows(kv, encoder: str, params_key: str) -> list[TableRows]:
    (ds, scope), items = kv
    rows = []
    for prio, episode_id, step_id, cam, vec in items:
        rows.append(
            TableRows(
                "local_index",
                ds,
                f"{params_key}|{scope}",
                f"{scope}|{prio:.17f}|{episode_id}|{step_id}|{cam}",
                {
                    "dataset": [ds],
                    "camera": [scope],
                    "encoder": [encoder],
                    "episode_id": [episode_id],
                    "step_id": [step_id],
                    "priority": [prio],
                    "vector": [vec],
                },
            )
        )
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


class WriteAnnSegmentsFn(beam.DoFn):
    """(dataset, embeddings paths) -> that dataset's ANN segment files (one per camera, staged),
    emitted as FileEntry rows of the tables in ANN_TABLES (lake/ann.py)."""

    def __init__(self, lake: str, staging_subdir: str, encoder: str, params: AnnParams):
        self._lake, self._subdir, self._encoder, self._params = lake, staging_subdir, encoder, params

    def process(self, kv):
        dataset, paths = kv
        lake = Path(self._lake)
        rel = [str(Path(p).resolve().relative_to(lake.resolve())) for p in sorted(paths)]
        sums: dict = {}
        segments = write_dataset_segments(lake, self._encoder, dataset, rel, "index", self._params, self._subdir, sums)
        yield from staged_entries(self._subdir, dataset, segments, sums)


class BuildIndex(beam.PTransform):
    """Composite: embeddings files -> staged centroids, local-index files and ANN segments."""

    def __init__(self, params: IndexParams, lake: str, staging_subdir: str):
        super().__init__()
        self._p = params
        self._lake = lake
        self._subdir = staging_subdir

    def expand(self, tasks):
        pipeline = self._p
        frames = tasks | "ReadEmbeddings" >> beam.ParDo(ReadEmbeddingsFn())
        centroids = (
            frames
            | "ByScope" >> beam.FlatMap(_scopes)
            | "VectorsByScope" >> beam.Map(lambda kv: (kv[0], kv[1][4]))
            | "Mean" >> beam.CombinePerKey(MeanCombineFn())
            | "CentroidRows" >> beam.Map(_centroid_rows, pipeline.encoder)
        )
        prioritised = (
            frames
            | "ByCamera" >> beam.Map(lambda item: ((item[0], item[3]), item))
            | "Priority" >> beam.Map(_with_priority, pipeline.seed)
        )
        if pipeline.sampling == "random":
            sampled = prioritised | "BottomK" >> beam.combiners.Top.SmallestPerKey(pipeline.sample_size, key=lambda x: x[:4])
        else:
            sampled = (
                prioritised
                | "GroupScope" >> beam.GroupByKey()
                | "ClusterDraw"
                >> beam.Map(
                    lambda kv: (kv[0], cluster_sample(list(kv[1]), pipeline.sample_size, pipeline.clusters, pipeline.seed))
                )
            )
        samples = sampled | "SampleRows" >> beam.FlatMap(_sample_rows, pipeline.encoder, pipeline.key())
        table_files = (
            (centroids, samples)
            | "MergeIndexRows" >> beam.Flatten()
            | "WriteLakePartitions" >> beam.ParDo(WriteLakePartitionsFn(self._lake, self._subdir))
        )
        ann_files = (
            tasks
            | "PathsByDataset" >> beam.Map(lambda t: (t.dataset, t.path))
            | "GroupDatasetFiles" >> beam.GroupByKey()
            | "WriteAnnSegments" >> beam.ParDo(WriteAnnSegmentsFn(self._lake, self._subdir, pipeline.encoder, AnnParams()))
        )
        return (table_files, ann_files) | "AllStagedFiles" >> beam.Flatten()


def run_index_pipeline(
    tasks: Sequence[EmbeddingsTask],
    params: IndexParams,
    lake: str,
    staging_subdir: str,
    pipeline_args: Sequence[str] = (),
    pipeline: Optional[beam.Pipeline] = None,
) -> list[FileEntry]:
    return run_to_staging(
        lake, staging_subdir, "BuildIndex", tasks, BuildIndex(params, lake, staging_subdir), pipeline_args, pipeline
    )
