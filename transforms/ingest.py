"""The ingest pipeline: TFRecord shards -> decoded episodes -> unified rows -> staged Parquet files.

    shards | ReadShardRecords | UnifyEpisodes | WriteLakePartitions | CollectStagedFiles

One element type flows after decoding, `TableRows` (quarantine entries are rows of the quarantine
table), so the pipeline needs no tagged outputs and runs the same on every runner.

Per-episode problems become `quarantine` rows; records lost to a corrupt shard are quarantined one
by one (dataset_info.json says how many there were), so input = ingested + quarantined + filtered."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

import apache_beam as beam
from apache_beam.options.pipeline_options import PipelineOptions

from schemas.errors import EpisodeError
from schemas.spec import DatasetSpec
from transforms.adapters import record_ref, unify_episode
from transforms.rlds import Shard, ShardCorruption, decode_episode, load_features, read_tfrecords, skip_image_decoders
from warehouse.lake import FileEntry, write_partition_file

QUARANTINE = "quarantine"
STAGED_MANIFEST = "staged.json"


@dataclass(frozen=True)
class ShardTask:
    """One shard to read, with everything a worker needs to unify its episodes."""

    dataset: str
    source: str
    shard: Shard
    input_hash: str


@dataclass(frozen=True)
class TableRows:
    """Rows of one table for one episode (or one quarantine entry), routed to the writer."""

    table: str
    dataset: str
    input_hash: str
    key: str
    columns: dict[str, list]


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


class WriteLakePartitionsFn(beam.DoFn):
    """Buffer rows per (table, dataset) and write Parquet files of bounded size into staging.

    Rows inside a file are sorted by key, and a file's name derives from its inputs and keys, so the
    same episodes always give the same file."""

    def __init__(self, lake: str, staging_subdir: str, max_bytes: int = 64 << 20):
        self._lake = lake
        self._subdir = staging_subdir
        self._max_bytes = max_bytes

    def start_bundle(self):
        self._buffers: dict[tuple[str, str, str], list[TableRows]] = {}
        self._sizes: dict[tuple[str, str, str], int] = {}

    def _flush(self, group) -> FileEntry:
        items = sorted(self._buffers.pop(group), key=lambda r: r.key)
        self._sizes.pop(group, None)
        table, dataset, input_hash = group
        columns: dict[str, list] = {}
        for item in items:
            for name, values in item.columns.items():
                columns.setdefault(name, []).extend(values)
        keys = "|".join(dict.fromkeys(item.key for item in items))
        return write_partition_file(self._lake, self._subdir, table, dataset, columns, f"{input_hash}|{keys}")

    def process(self, rows: TableRows):
        group = (rows.table, rows.dataset, rows.input_hash)
        self._buffers.setdefault(group, []).append(rows)
        size = sum(len(v) for v in rows.columns.get("jpeg", ())) + 64 * len(next(iter(rows.columns.values())))
        self._sizes[group] = self._sizes.get(group, 0) + size
        if self._sizes[group] >= self._max_bytes:
            yield self._flush(group)

    def finish_bundle(self):
        from apache_beam.transforms.window import GlobalWindow
        from apache_beam.utils.windowed_value import WindowedValue

        for group in list(self._buffers):
            yield WindowedValue(self._flush(group), 0, [GlobalWindow()])


def _write_staged_manifest(entries: list[FileEntry], path: str) -> str:
    data = sorted((e.to_dict() for e in entries), key=lambda d: d["path"])
    Path(path).write_text(json.dumps({"files": data}, indent=1))
    return path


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


RUNNER_ALIASES = {"DaskRunner": "apache_beam.runners.dask.dask_runner.DaskRunner"}


def default_pipeline_options(args: Sequence[str] = ()) -> PipelineOptions:
    """DirectRunner unless the args say otherwise; any Beam option passes through."""
    args = [
        f"--runner={RUNNER_ALIASES.get(a.split('=', 1)[1], a.split('=', 1)[1])}" if a.startswith("--runner=") else a
        for a in args
    ]
    if not any(a.startswith("--runner") for a in args):
        args.append("--runner=DirectRunner")
    return PipelineOptions(args)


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
    manifest = str(Path(lake) / staging_subdir / STAGED_MANIFEST)
    (Path(lake) / staging_subdir).mkdir(parents=True, exist_ok=True)
    total = sum(t.shard.expected_records for t in tasks) if progress else 0
    p = pipeline if pipeline is not None else beam.Pipeline(options=default_pipeline_options(pipeline_args))
    with p:
        (
            p
            | "ListShards" >> beam.Create(tasks)
            | "Ingest" >> IngestShards(specs, lake, staging_subdir, total)
            | "CollectStagedFiles" >> beam.combiners.ToList()
            | "WriteStagedManifest" >> beam.Map(_write_staged_manifest, manifest)
        )
    data = json.loads(Path(manifest).read_text())
    return [FileEntry.from_dict(d) for d in data["files"]]
