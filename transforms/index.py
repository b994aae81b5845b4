"""Centroids (paper eq. 2) and sampled local indexes (paper Stage 2) from the lake's embeddings.

    embeddings files | ReadEmbeddings -+-> per (dataset, camera) and per dataset: CombinePerKey(mean)
                     |  (chunks of     \\-> sample: bottom-k by seeded hash (random) or k-means + even
                     |   <= 4096 rows)     draw per cluster (cluster)
                     \\-> per dataset: its files -> one ANN segment per camera (lake/ann.py)

Samples are per (dataset, camera), so each holds frames of one viewpoint. Random sampling keeps, the S frames with the smallest seeded hash priority: a uniform
sample without replacement that stays uniform when frames are appended later (new frames enter only
if their priority is among the S smallest), and is reproducible by seed."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import apache_beam as beam
import numpy as np

from lake.ann import AnnParams, staged_entries, write_dataset_segments
from lake.files import FileEntry
from transforms.lakeio import TableRows, WriteLakePartitionsFn, run_to_staging
from transforms.sampling import ALL_CAMERAS, priority, routing_stats, write_mmap_sidecars  # noqa: F401 (re-exported)
from transforms.tasks import EmbeddingsTask, IndexParams

CHUNK_ROWS = 4096  # rows a record batch: the pipeline moves chunks, not frames (~60 us of Beam overhead each)


@dataclass(frozen=True)
class Chunk:
    """One record batch's rows of one (dataset, camera) from one embeddings file."""

    dataset: str
    camera: str
    episodes: list
    steps: np.ndarray  # int32
    vectors: np.ndarray  # float16 [rows, dim]


class ReadEmbeddingsFn(beam.DoFn):
    def process(self, task: EmbeddingsTask):
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        parquet_file = pq.ParquetFile(task.path)
        columns = ["dataset", "episode_id", "step_id", "camera", "vector"]
        for batch in parquet_file.iter_batches(batch_size=CHUNK_ROWS, columns=columns):
            for (ds, cam), rows in _groups(batch):
                sub = batch.take(rows) if len(rows) < batch.num_rows else batch
                vec = sub.column("vector")
                dim = len(vec[0]) if len(vec) else 0
                values = pc.list_flatten(vec).to_numpy(zero_copy_only=False).reshape(-1, dim)
                yield Chunk(ds, cam, sub.column("episode_id").to_pylist(), np.asarray(sub.column("step_id"), np.int32), values)


def _groups(batch) -> list:
    """((dataset, camera), row numbers) of a record batch's rows, in first-seen order."""
    keys = list(zip(batch.column("dataset").to_pylist(), batch.column("camera").to_pylist()))
    out: dict = {}
    for i, key in enumerate(keys):
        out.setdefault(key, []).append(i)
    return [(key, np.asarray(rows)) for key, rows in out.items()]


class MeanCombineFn(beam.CombineFn):
    """Exact mean in float64 of (sum, count) partials: a sum of float16 values in float64 is exact
    (53 bits hold any sum of 11-bit mantissas this size), so the order partials merge in never
    changes a bit."""

    def create_accumulator(self):
        return None, 0

    def add_input(self, acc, partial):
        return self.merge_accumulators([acc, partial])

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


def _chunk_sums(chunk: Chunk):
    """The chunk's (sum, count) for its (dataset, camera) and for its dataset (all cameras)."""
    partial = (np.asarray(chunk.vectors, np.float64).sum(axis=0), len(chunk.steps))
    return [((chunk.dataset, chunk.camera), partial), ((chunk.dataset, ALL_CAMERAS), partial)]


def _centroid_rows(kv, encoder: str) -> TableRows:
    (ds, cam), (mean, n) = kv
    return TableRows(
        "centroids",
        ds,
        f"{encoder}|centroids",
        f"{cam}",
        {"dataset": [ds], "camera": [cam], "encoder": [encoder], "count": [n], "vector": [mean.tolist()]},
    )


def _candidates(chunk: Chunk, seed: int, keep: Optional[int]):
    """((dataset, camera), [(priority, episode_id, step_id, camera, vector)]): the chunk's rows with
    their seeded priorities, only the `keep` smallest (by the full key) when given."""
    prio = np.asarray(
        [priority(seed, chunk.dataset, chunk.camera, e, int(s), chunk.camera) for e, s in zip(chunk.episodes, chunk.steps)]
    )
    rows = np.arange(len(prio))
    if keep is not None and len(prio) > keep:
        rows = rows[prio <= np.partition(prio, keep - 1)[keep - 1]]  # ties at the border kept, cut below
    items = [(float(prio[i]), chunk.episodes[i], int(chunk.steps[i]), chunk.camera, chunk.vectors[i].copy()) for i in rows]
    return (chunk.dataset, chunk.camera), (sorted(items, key=lambda x: x[:4])[:keep] if keep is not None else items)


class BottomKFn(beam.CombineFn):
    """The k items smallest by (priority, episode_id, step_id, camera) of lists of candidates: what
    Top.SmallestPerKey gives over single items, merged a chunk's list at a time."""

    def __init__(self, k: int):
        self._k = k

    def create_accumulator(self):
        return []

    def add_input(self, acc, items):
        return self.merge_accumulators([acc, items])

    def merge_accumulators(self, accs):
        return sorted((x for acc in accs for x in acc), key=lambda x: x[:4])[: self._k]

    def extract_output(self, acc):
        return acc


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
        chunks = tasks | "ReadEmbeddings" >> beam.ParDo(ReadEmbeddingsFn())
        centroids = (
            chunks
            | "SumsByScope" >> beam.FlatMap(_chunk_sums)
            | "Mean" >> beam.CombinePerKey(MeanCombineFn())
            | "CentroidRows" >> beam.Map(_centroid_rows, pipeline.encoder)
        )
        if pipeline.sampling == "random":
            sampled = (
                chunks
                | "Candidates" >> beam.Map(_candidates, pipeline.seed, pipeline.sample_size)
                | "BottomK" >> beam.CombinePerKey(BottomKFn(pipeline.sample_size))
            )
        else:
            sampled = (
                chunks
                | "Candidates" >> beam.Map(_candidates, pipeline.seed, None)
                | "GroupScope" >> beam.GroupByKey()
                | "ClusterDraw"
                >> beam.Map(
                    lambda kv: (
                        kv[0],
                        cluster_sample(
                            [x for part in kv[1] for x in part], pipeline.sample_size, pipeline.clusters, pipeline.seed
                        ),
                    )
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
            | "WriteAnnSegments"
            >> beam.ParDo(WriteAnnSegmentsFn(self._lake, self._subdir, pipeline.encoder, AnnParams(kind=pipeline.ann_kind)))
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
