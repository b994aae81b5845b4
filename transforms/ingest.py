"""The ingest pipeline: TFRecord shards -> decoded episodes -> unified rows -> staged Parquet files.

    shards | ReadEpisodeKeys | CollectKeys                   (pipeline 1: keys; identities decided)
    shards+identities | ReadShardRecords | UnifyEpisodes | WriteLakePartitions | CollectStagedFiles

A first, cheap pass reads each record's content hash and source identifiers (no step is decoded),
so that every episode's id, and whether it is a copy of another, is decided for the whole dataset
before any episode is unified (transforms/identity.py). Each shard task then carries its records'
identities into the second pass, which reads the shards again: a shuffle of whole episodes would
hold the dataset in memory, and a side input is recomputed per bundle on DaskRunner (it deadlocked
a 2-worker cluster).

One element type flows after decoding, `TableRows` (quarantine and duplicate entries are rows of
their tables), so the pipeline needs no tagged outputs and runs the same on every runner.

Per-episode problems become `quarantine` rows; records lost to a corrupt shard are quarantined one
by one (dataset_info.json says how many there were), so input = ingested + quarantined + filtered
+ duplicate."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

import apache_beam as beam

from lake.faults import kill_point
from lake.files import FileEntry
from schemas.errors import EpisodeError
from schemas.spec import DatasetSpec
from transforms.adapters import record_ref, unify_episode
from transforms.identity import EpisodeKey, assign_identities
from transforms.lakeio import TableRows, WriteLakePartitionsFn, default_pipeline_options, run_to_staging, running
from transforms.rlds import (
    ShardCorruptionError,
    decode_episode,
    load_features,
    read_tfrecords,
    record_identifiers,
    skip_image_decoders,
)
from transforms.tasks import ShardTask

QUARANTINE = "quarantine"
DUPLICATES = "duplicates"
KEYS_FILE = "episode_keys.json"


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
        except ShardCorruptionError as exc:
            lost = max(task.shard.expected_records, exc.index + 1)
            for i in range(exc.index, lost):
                yield (_quarantine_rows(task, f"{task.shard.name}#{i}", f"unreadable record: shard {exc}"))
            return
        except OSError as exc:
            for i in range(task.shard.expected_records):
                yield (_quarantine_rows(task, f"{task.shard.name}#{i}", f"unreadable shard: {exc}"))
            return
        for i in range(n, task.shard.expected_records):
            yield _quarantine_rows(
                task, f"{task.shard.name}#{i}", f"missing record: shard ended after {n} of {task.shard.expected_records}"
            )

    def teardown(self):
        if self._bar is not None:
            self._bar.close()


class ReadEpisodeKeysFn(beam.DoFn):
    """The first pass: each readable record's content hash and source identifiers. What cannot be
    read is left to the second pass, which quarantines it."""

    def __init__(self, specs: dict[str, DatasetSpec]):
        self._specs = specs

    def process(self, task: ShardTask):
        keys = self._specs[task.dataset].episode_keys
        try:
            for index, raw in read_tfrecords(task.shard.path):
                yield EpisodeKey(
                    task.dataset,
                    task.source,
                    task.shard.split,
                    task.split_order,
                    task.shard.name,
                    task.shard.index,
                    index,
                    hashlib.sha1(raw).hexdigest(),
                    record_identifiers(raw, keys),
                )
        except (ShardCorruptionError, OSError):
            return


def read_episode_keys(
    tasks: Sequence[ShardTask], specs: dict[str, DatasetSpec], lake: str, staging_subdir: str, pipeline_args: Sequence[str] = ()
) -> list[EpisodeKey]:
    """The first pass as its own pipeline (distributed like the second): every record's key."""
    out = Path(lake) / staging_subdir / KEYS_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    with running(beam.Pipeline(options=default_pipeline_options(pipeline_args))) as pipeline:
        (
            pipeline
            | "ListShards" >> beam.Create(list(tasks))
            | "ReadEpisodeKeys" >> beam.ParDo(ReadEpisodeKeysFn(specs))
            | "CollectKeys" >> beam.combiners.ToList()
            | "WriteKeys" >> beam.Map(_write_keys, str(out))
        )
    return [EpisodeKey(**row) for row in json.loads(out.read_text())]


def _write_keys(keys: list[EpisodeKey], path: str) -> None:
    Path(path).write_text(json.dumps([dataclasses.asdict(k) for k in keys]))


def with_identities(
    tasks: Sequence[ShardTask], keys: Iterable[EpisodeKey], existing: Optional[dict[str, dict[str, str]]] = None
) -> list[ShardTask]:
    """Each shard task carrying the identity of each of its records, decided per dataset over all
    of its keys (transforms/identity.py): the second pass needs no side input or shuffle."""
    by_dataset: dict[str, list[EpisodeKey]] = {}
    for k in keys:
        by_dataset.setdefault(k.dataset, []).append(k)
    decided = {ds: assign_identities(ks, (existing or {}).get(ds, {})) for ds, ks in by_dataset.items()}
    out = []
    for task in tasks:
        mine = decided.get(task.dataset, {})
        prefix = task.shard.name + "#"
        out.append(
            dataclasses.replace(
                task, identities={int(ref[len(prefix) :]): ident for ref, ident in mine.items() if ref.startswith(prefix)}
            )
        )
    return out


def _duplicate_rows(task: ShardTask, reference: str, duplicate_of: str) -> TableRows:
    row = {
        "dataset": task.dataset,
        "source": task.source,
        "split": task.shard.split,
        "reference": reference,
        "duplicate_of": duplicate_of,
    }
    return TableRows(DUPLICATES, task.dataset, task.input_hash, reference, {k: [v] for k, v in row.items()})


class UnifyEpisodesFn(beam.DoFn):
    """Decode a record with its builder's features and unify it under the id decided for it (a copy
    of another record becomes a duplicates row, undecoded); features load once per worker."""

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
        kill_point("ingest:unify")
        ref = record_ref(task.dataset, task.source, task.shard.split, task.shard.name, index, raw)
        identity = (task.identities or {}).get(index)
        if identity is None:  # read now but not by the first pass: the shard changed under us
            yield _quarantine_rows(task, ref.reference, "record was not readable when episode identities were decided")
            return
        if identity.is_duplicate:
            yield _duplicate_rows(task, ref.reference, identity.duplicate_of)
            return
        try:
            features, decoders = self._features_for(task.source)
            episode = decode_episode(features, raw, decoders)
            rows = unify_episode(episode, self._specs[task.dataset], ref, identity.episode_id)
        except EpisodeError as exc:
            yield _quarantine_rows(task, ref.reference, str(exc))
            return
        for table, columns in rows.tables.items():
            yield TableRows(table, task.dataset, task.input_hash, rows.episode_id, columns)


class IngestShards(beam.PTransform):
    """Composite: shard tasks -> staged Parquet files (one FileEntry per file written).

    `existing`: per dataset, the episode ids already in the lake and their content hashes (an
    append); a record with one of those contents is a duplicate, and those ids are taken."""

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
    existing: Optional[dict[str, dict[str, str]]] = None,
) -> list[FileEntry]:
    """Run the ingest: the keys pass, the identities decided, then the unify pass on the given (or a
    new) pipeline; returns the staged files it wrote."""
    tasks = list(tasks)
    keys = read_episode_keys(tasks, specs, lake, staging_subdir, pipeline_args)
    tasks = with_identities(tasks, keys, existing)
    total = sum(t.shard.expected_records for t in tasks) if progress else 0
    return run_to_staging(
        lake, staging_subdir, "Ingest", tasks, IngestShards(specs, lake, staging_subdir, total), pipeline_args, pipeline
    )
