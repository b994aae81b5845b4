"""Beam pieces shared by every pipeline that writes the lake: the row type, the partition writer,
the staged-files manifest and the pipeline options."""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import apache_beam as beam
import numpy as np
from apache_beam.options.pipeline_options import PipelineOptions

from lake.files import FileEntry, write_partition_file

STAGED_MANIFEST = "staged.json"


@dataclass(frozen=True)
class TableRows:
    """Rows of one table for one episode (or one quarantine entry), routed to the writer."""

    table: str
    dataset: str
    input_hash: str
    key: str
    columns: dict[str, list]


def _row_bytes(columns: dict[str, list]) -> int:
    """Rough in-memory size of some rows (binary and array values counted; 64 bytes a row else)."""
    n = 0
    for values in columns.values():
        for value in values:
            if isinstance(value, (bytes, bytearray)):
                n += len(value)
            elif isinstance(value, np.ndarray):
                n += value.nbytes
    return n + 64 * len(next(iter(columns.values()), ()))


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
        self._sizes[group] = self._sizes.get(group, 0) + _row_bytes(rows.columns)
        if self._sizes[group] >= self._max_bytes:
            yield self._flush(group)

    def finish_bundle(self):
        from apache_beam.transforms.window import GlobalWindow
        from apache_beam.utils.windowed_value import WindowedValue

        for group in list(self._buffers):
            yield WindowedValue(self._flush(group), 0, [GlobalWindow()])


def write_staged_manifest(entries: list[FileEntry], path: str) -> str:
    data = sorted((e.to_dict() for e in entries), key=lambda d: d["path"])
    Path(path).write_text(json.dumps({"files": data}, indent=1))
    return path


def read_staged_manifest(path: str) -> list[FileEntry]:
    return [FileEntry.from_dict(d) for d in json.loads(Path(path).read_text())["files"]]


RUNNER_ALIASES = {"DaskRunner": "apache_beam.runners.dask.dask_runner.DaskRunner"}


# Beam's in-process direct runner. `DirectRunner` itself first tries to download the Prism (Go)
# runner from GitHub on every run: offline that costs ~0.1 s, opens a worker-pool port and leaves a
# /tmp/beam-temp* dir behind; online it would run our pipelines on an engine the tests never ran.
DEFAULT_RUNNER = "FnApiRunner"


def default_pipeline_options(args: Sequence[str] = ()) -> PipelineOptions:
    """The in-process direct runner unless the args say otherwise; any Beam option passes through."""
    args = [
        f"--runner={RUNNER_ALIASES.get(a.split('=', 1)[1], a.split('=', 1)[1])}" if a.startswith("--runner=") else a for a in args
    ]
    if not any(a.startswith("--runner") for a in args):
        args.append(f"--runner={DEFAULT_RUNNER}")
    return PipelineOptions(args)


@contextlib.contextmanager
def running(pipeline: beam.Pipeline):
    """`with pipeline:` (build, run, wait), then close the dask.distributed client Beam's DaskRunner
    opened for the run: it never closes it, and an open client keeps reconnecting to a scheduler
    that may be gone (at interpreter exit it logged a trace through closed streams). Closing a
    client leaves the cluster it talked to running."""
    try:
        with pipeline:
            yield pipeline
    finally:
        client = getattr(getattr(pipeline, "result", None), "client", None)
        if client is not None and callable(getattr(client, "close", None)):
            client.close()


def run_to_staging(
    lake: str,
    staging_subdir: str,
    label: str,
    items: Sequence,
    transform: beam.PTransform,
    pipeline_args: Sequence[str] = (),
    pipeline: Optional[beam.Pipeline] = None,
) -> list[FileEntry]:
    """Run `Create(items) | transform` (a transform that writes staged lake files and emits their
    FileEntry) on the given or a new pipeline; collect the entries through a staged manifest."""
    manifest = str(Path(lake) / staging_subdir / STAGED_MANIFEST)
    (Path(lake) / staging_subdir).mkdir(parents=True, exist_ok=True)
    pipe = pipeline if pipeline is not None else beam.Pipeline(options=default_pipeline_options(pipeline_args))
    with running(pipe):
        (
            pipe
            | f"List{label}" >> beam.Create(list(items))
            | label >> transform
            | "CollectStagedFiles" >> beam.combiners.ToList()
            | "WriteStagedManifest" >> beam.Map(write_staged_manifest, manifest)
        )
    return read_staged_manifest(manifest)
