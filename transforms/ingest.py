"""The ingest pipeline: TFRecord shards -> decoded episodes -> unified rows -> staged Parquet files.

    shards | ReadEpisodeKeys | GroupByDataset | AssignIdentities ----------------+ (side input)
    shards | ReadShardRecords | UnifyEpisodes(identities) | WriteLakePartitions | CollectStagedFiles

A first, cheap pass reads each record's content hash and source identifiers (no step is decoded),
so that every episode's id, and whether it is a copy of another, is decided for the whole dataset
before any episode is unified (transforms/identity.py). The second pass reads the shards again: a
shuffle of whole episodes would hold the dataset in memory.

One element type flows after decoding, `TableRows` (quarantine and duplicate entries are rows of
their tables), so the pipeline needs no tagged outputs and runs the same on every runner.

Per-episode problems become `quarantine` rows; records lost to a corrupt shard are quarantined one
by one (dataset_info.json says how many there were), so input = ingested + quarantined + filtered
+ duplicate."""

from __future__ import annotations

import hashlib
import sys
from dataclasses import dataclass
from typing import Any, Iterable, Optional, Sequence

import apache_beam as beam

from schemas.errors import EpisodeError
from schemas.spec import DatasetSpec
from transforms.adapters import record_ref, unify_episode
from transforms.identity import EpisodeKey, Identity, assign_identities
from transforms.lakeio import TableRows, WriteLakePartitionsFn, run_to_staging
from transforms.rlds import (Shard, ShardCorruption, decode_episode, load_features, read_tfrecords, record_identifiers,
                             skip_image_decoders)
from warehouse.lake import FileEntry

QUARANTINE = "quarantine"
DUPLICATES = "duplicates"


@dataclass(frozen=True)
class ShardTask:
    """One shard to read, with everything a worker needs to unify its episodes."""

    dataset: str
    source: str
    shard: Shard
    input_hash: str
    split_order: int = 0  # the split's place in dataset_info.json: earlier splits' copies land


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


class ReadEpisodeKeysFn(beam.DoFn):
    """The first pass: each readable record's content hash and source identifiers. What cannot be
    read is left to the second pass, which quarantines it."""

    def __init__(self, specs: dict[str, DatasetSpec]):
        self._specs = specs

    def process(self, task: ShardTask):
        keys = self._specs[task.dataset].episode_keys
        try:
            for index, raw in read_tfrecords(task.shard.path):
                yield EpisodeKey(task.dataset, task.source, task.shard.split, task.split_order, task.shard.name,
                                 task.shard.index, index, hashlib.sha1(raw).hexdigest(), record_identifiers(raw, keys))
        except (ShardCorruption, OSError):
            return


def _identities_of(kv, existing: dict[str, dict[str, str]]) -> list[tuple[tuple[str, str], Identity]]:
    dataset, keys = kv
    return [((dataset, ref), ident) for ref, ident in assign_identities(keys, existing.get(dataset, {})).items()]


class AssignIdentities(beam.PTransform):
    """Composite: shard tasks -> ((dataset, reference), Identity) for every readable record."""

    def __init__(self, specs: dict[str, DatasetSpec], existing: dict[str, dict[str, str]]):
        super().__init__()
        self._specs = specs
        self._existing = existing

    def expand(self, tasks):
        return (
            tasks
            | "ReadEpisodeKeys" >> beam.ParDo(ReadEpisodeKeysFn(self._specs))
            | "KeysByDataset" >> beam.Map(lambda key: (key.dataset, key))
            | "GroupKeysByDataset" >> beam.GroupByKey()
            | "DecideIdentities" >> beam.FlatMap(_identities_of, self._existing)
        )


def _duplicate_rows(task: ShardTask, reference: str, duplicate_of: str) -> TableRows:
    row = {"dataset": task.dataset, "source": task.source, "split": task.shard.split, "reference": reference,
           "duplicate_of": duplicate_of}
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

    def process(self, item, identities):
        if isinstance(item, TableRows):  # quarantined while reading: pass through
            yield item
            return
        task, index, raw = item
        ref = record_ref(task.dataset, task.source, task.shard.split, task.shard.name, index, raw)
        identity = identities.get((task.dataset, ref.reference))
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

    def __init__(self, specs: dict[str, DatasetSpec], lake: str, staging_subdir: str, progress_total: int = 0,
                 existing: Optional[dict[str, dict[str, str]]] = None):
        super().__init__()
        self._specs = specs
        self._lake = lake
        self._subdir = staging_subdir
        self._progress_total = progress_total
        self._existing = existing or {}

    def expand(self, tasks):
        identities = tasks | "AssignIdentities" >> AssignIdentities(self._specs, self._existing)
        return (
            tasks
            | "ReadShardRecords" >> beam.ParDo(ReadShardRecordsFn(self._progress_total))
            | "UnifyEpisodes" >> beam.ParDo(UnifyEpisodesFn(self._specs), identities=beam.pvalue.AsDict(identities))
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
    """Run the ingest on the given (or a new) pipeline; returns the staged files it wrote."""
    tasks = list(tasks)
    total = sum(t.shard.expected_records for t in tasks) if progress else 0
    return run_to_staging(lake, staging_subdir, "Ingest", tasks,
                          IngestShards(specs, lake, staging_subdir, total, existing), pipeline_args, pipeline)
