"""The ingest pipeline: TFRecord shards -> decoded episodes -> unified rows -> staged Parquet files.

    shards | ReadShardRecords | UnifyEpisodes | WriteLakePartitions | CollectStagedFiles

One element type flows after decoding, `TableRows` (quarantine entries are rows of the quarantine
table), so the pipeline needs no tagged outputs and runs the same on every runner.

Per-episode problems become `quarantine` rows; records lost to a corrupt shard are quarantined one
by one (dataset_info.json says how many there were), so input = ingested + quarantined + filtered."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any, Iterable, Optional, Sequence

import apache_beam as beam

from schemas.errors import EpisodeError
from schemas.spec import DatasetSpec
from transforms.adapters import record_ref, unify_episode
from transforms.lakeio import TableRows, WriteLakePartitionsFn, run_to_staging
from transforms.rlds import Shard, ShardCorruption, decode_episode, load_features, read_tfrecords, skip_image_decoders
from warehouse.lake import FileEntry

QUARANTINE = "quarantine"


@dataclass(frozen=True)
class ShardTask:
    """One shard to read, with everything a worker needs to unify its episodes."""

    dataset: str
    source: str
    shard: Shard
    input_hash: str


def _quarantine_rows(task: ShardTask, reference: str, reason: str) -> TableRows:
    row = {"dataset": task.dataset, "source": task.source, "reference": reference, "reason": reason}
    return TableRows(QUARANTINE, task.dataset, task.input_hash, reference, {k: [v] for k, v in row.items()})


class ReadShardRecordsFn(beam.DoFn):
    """Read one shard's records with CRC checks; a corrupt tail quarantines each record it held."""

    def __init__(self, progress_total: int = 0):
        self._progress_total = progress_total
        self._bar = None

    def setup(self):
        if self._progress_total and sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=self._progress_total, unit="ep", desc="ingest", file=sys.stderr, leave=False)

    def process(self, task: ShardTask):
        n = 0
        try:
            for index, raw in read_tfrecords(task.shard.path):
                n += 1
                if self._bar is not None:
                    self._bar.update(1)
                yield task, index, raw
        except ShardCorruption as exc:
            lost = max(task.shard.expected_records, exc.index + 1)
            for i in range(exc.index, lost):
                yield (
                    _quarantine_rows(task, f"{task.shard.name}#{i}", f"unreadable record: shard {exc}")
                )
            return
        except OSError as exc:
            for i in range(task.shard.expected_records):
                yield (
                    _quarantine_rows(task, f"{task.shard.name}#{i}", f"unreadable shard: {exc}")
                )
            return
        for i in range(n, task.shard.expected_records):
            yield _quarantine_rows(task, f"{task.shard.name}#{i}", f"missing record: shard ended after {n} of {task.shard.expected_records}")

    def teardown(self):
        if self._bar is not None:
            self._bar.close()


class UnifyEpisodesFn(beam.DoFn):
    """Decode a record with its builder's features and unify it; features load once per worker."""

    def __init__(self, specs: dict[str, DatasetSpec]):
        self._specs = specs
        self._features: dict[str, Any] = {}

    def setup(self):
        self._features = {}

    def _features_for(self, builder_dir: str):
        if builder_dir not in self._features:
            features = load_features(builder_dir)
            self._features[builder_dir] = (features, skip_image_decoders(features))
        return self._features[builder_dir]

    def process(self, item):
        if isinstance(item, TableRows):  # quarantined while reading: pass through
            yield item
            return
        task, index, raw = item
        ref = record_ref(task.dataset, task.source, task.shard.name, index, raw)
        try:
            features, decoders = self._features_for(task.source)
            episode = decode_episode(features, raw, decoders)
            rows = unify_episode(episode, self._specs[task.dataset], ref)
        except EpisodeError as exc:
            yield _quarantine_rows(task, ref.reference, str(exc))
            return
        for table, columns in rows.tables.items():
            yield TableRows(table, task.dataset, task.input_hash, rows.episode_id, columns)


class IngestShards(beam.PTransform):
    """Composite: shard tasks -> staged Parquet files (one FileEntry per file written)."""

    def __init__(self, specs: dict[str, DatasetSpec], lake: str, staging_subdir: str, progress_total: int = 0):
        super().__init__()
        self._specs = specs
        self._lake = lake
        self._subdir = staging_subdir
        self._progress_total = progress_total

    def expand(self, tasks):
        return (
            tasks
            | "ReadShardRecords" >> beam.ParDo(ReadShardRecordsFn(self._progress_total))
            | "UnifyEpisodes" >> beam.ParDo(UnifyEpisodesFn(self._specs))
            | "WriteLakePartitions" >> beam.ParDo(WriteLakePartitionsFn(self._lake, self._subdir))
        )


def run_ingest_pipeline(
    tasks: Iterable[ShardTask],
    specs: dict[str, DatasetSpec],
    lake: str,
    staging_subdir: str,
    pipeline_args: Sequence[str] = (),
    pipeline: Optional[beam.Pipeline] = None,
    progress: bool = False,
) -> list[FileEntry]:
    """Run the ingest on the given (or a new) pipeline; returns the staged files it wrote."""
    tasks = list(tasks)
    total = sum(t.shard.expected_records for t in tasks) if progress else 0
    return run_to_staging(lake, staging_subdir, "Ingest", tasks, IngestShards(specs, lake, staging_subdir, total),
                          pipeline_args, pipeline)
