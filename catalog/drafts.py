"""Composing a new version from its parent: the datasets an operation touched replace their old
partitions; every other dataset is carried over unchanged."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Callable, Iterable, Optional

from catalog.artifacts import Artifacts, DatasetRecord
from catalog.versions import Version, VersionDraft
from lake.files import FileEntry


def dummy_frames(lake, files: Iterable[FileEntry]) -> int:
    """How many frames of these files are placeholders (read from their `dummy` column only)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    total = 0
    for entry in files:
        if entry.table == "frames" and entry.rows:
            total += int(pc.sum(pq.read_table(Path(lake) / entry.path, columns=["dummy"]).column("dummy")).as_py() or 0)
    return total


def dataset_record(
    *,
    hz: float,
    kind: str,
    status: str,
    reason: Optional[str],
    source: str,
    input_hash: str,
    spec_hash: str,
    episodes_in: int,
    files: Iterable[FileEntry],
    episodes_filtered: int = 0,
    frames_dummy: int = 0,
) -> DatasetRecord:
    """A dataset's line in the manifest; counts come from the files actually written."""
    rows: dict[str, int] = {}
    for entry in files:
        rows[entry.table] = rows.get(entry.table, 0) + entry.rows
    return DatasetRecord(
        hz=hz,
        kind=kind,
        status=status,
        reason=reason,
        source=source,
        input_hash=input_hash,
        spec_hash=spec_hash,
        episodes_in=episodes_in,
        episodes_ingested=rows.get("episodes", 0),
        episodes_quarantined=rows.get("quarantine", 0),
        episodes_filtered=episodes_filtered,
        episodes_duplicate=rows.get("duplicates", 0),
        steps=rows.get("steps", 0),
        frames=rows.get("frames", 0),
        frames_dummy=frames_dummy,
    )


def replace_datasets(
    parent: Optional[Version],
    operation: str,
    datasets: dict[str, DatasetRecord],
    files: list[FileEntry],
    inputs: list[dict[str, Any]],
) -> VersionDraft:
    """The parent with `datasets` replaced (their files, records and inputs). A parent of another
    lake schema carries nothing over: the new version holds only what this operation wrote."""
    from schemas.lake import LAKE_SCHEMA_VERSION

    if parent is not None and parent.schema_version != LAKE_SCHEMA_VERSION:
        draft = replace_datasets(None, operation, datasets, files, inputs)
        return draft
    touched = set(datasets)
    tables: dict[str, list[FileEntry]] = {}
    if parent is not None:
        for table, entries in parent.tables.items():
            tables[table] = [entry for entry in entries if entry.dataset not in touched]
    for entry in files:
        tables.setdefault(entry.table, []).append(entry)
    merged = {k: v for k, v in (parent.datasets.items() if parent else []) if k not in touched}
    merged.update(datasets)
    kept_inputs = [i for i in (parent.inputs if parent else []) if i.get("dataset") not in touched]
    artifacts = parent.artifacts.without_datasets(touched) if parent else Artifacts()
    return VersionDraft(operation, merged, tables, kept_inputs + inputs, config_hash(merged), artifacts)


def add_files(
    parent: Version,
    operation: str,
    files: list[FileEntry],
    artifacts: Artifacts,
    drop: Optional[Callable[[FileEntry], bool]] = None,
) -> VersionDraft:
    """The parent plus new files (and minus those `drop` selects), with updated artifacts."""
    tables: dict[str, list[FileEntry]] = {}
    for table, entries in parent.tables.items():
        tables[table] = [entry for entry in entries if not (drop and drop(entry))]
    for entry in files:
        tables.setdefault(entry.table, []).append(entry)
    return VersionDraft(operation, dict(parent.datasets), tables, list(parent.inputs), parent.config_hash, artifacts)


def config_hash(datasets: dict[str, DatasetRecord]) -> str:
    """Hash of the specs (adapter config) of every dataset in a version."""
    blob = json.dumps(sorted((name, record.spec_hash) for name, record in datasets.items()))
    return hashlib.sha256(blob.encode()).hexdigest()


def extend_dataset(
    parent: Optional[Version],
    operation: str,
    dataset: str,
    record: DatasetRecord,
    files: list[FileEntry],
    source_input: dict[str, Any],
    artifacts: Artifacts,
    drop: Iterable[str] = (),
) -> VersionDraft:
    """The parent plus one dataset's new files (an append): its record replaced, its source added to
    the inputs, and the `drop` paths (index files the new ones replace) removed."""
    dropped = set(drop)
    tables = {
        t: [entry for entry in entries if entry.path not in dropped] for t, entries in (parent.tables.items() if parent else [])
    }
    for entry in files:
        tables.setdefault(entry.table, []).append(entry)
    datasets = {**(parent.datasets if parent else {}), dataset: record}
    inputs = [*(parent.inputs if parent else []), source_input]
    return VersionDraft(operation, datasets, tables, inputs, config_hash(datasets), artifacts)
