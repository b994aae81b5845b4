"""Composing a new version from its parent: the datasets an operation touched replace their old
partitions; every other dataset is carried over unchanged."""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any, Callable, Iterable, Optional

from catalog.versions import Version, VersionDraft
from warehouse.lake import FileEntry


def dummy_frames(lake, files: Iterable[FileEntry]) -> int:
    """How many frames of these files are placeholders (read from their `dummy` column only)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    total = 0
    for e in files:
        if e.table == "frames" and e.rows:
            total += int(pc.sum(pq.read_table(Path(lake) / e.path, columns=["dummy"]).column("dummy")).as_py() or 0)
    return total


def dataset_record(
    *, hz: float, kind: str, status: str, reason: Optional[str], source: str, input_hash: str,
    spec_hash: str, episodes_in: int, files: Iterable[FileEntry], episodes_filtered: int = 0, frames_dummy: int = 0,
) -> dict[str, Any]:
    """A dataset's line in the manifest; counts come from the files actually written."""
    rows: dict[str, int] = {}
    for e in files:
        rows[e.table] = rows.get(e.table, 0) + e.rows
    return {
        "hz": hz,
        "kind": kind,
        "status": status,
        "reason": reason,
        "source": source,
        "input_hash": input_hash,
        "spec_hash": spec_hash,
        "episodes_in": episodes_in,
        "episodes_ingested": rows.get("episodes", 0),
        "episodes_quarantined": rows.get("quarantine", 0),
        "episodes_filtered": episodes_filtered,
        "episodes_duplicate": rows.get("duplicates", 0),
        "steps": rows.get("steps", 0),
        "frames": rows.get("frames", 0),
        "frames_dummy": frames_dummy,
    }


ACCOUNTED = ("episodes_ingested", "episodes_quarantined", "episodes_filtered", "episodes_duplicate")


def accounted_episodes(record: dict[str, Any]) -> int:
    """ingested + quarantined + filtered + duplicate: must equal episodes_in."""
    return sum(int(record.get(k, 0)) for k in ACCOUNTED)


def replace_datasets(
    parent: Optional[Version],
    operation: str,
    datasets: dict[str, dict[str, Any]],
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
            tables[table] = [e for e in entries if e.dataset not in touched]
    for e in files:
        tables.setdefault(e.table, []).append(e)
    merged = {k: v for k, v in (parent.datasets.items() if parent else []) if k not in touched}
    merged.update(datasets)
    kept_inputs = [i for i in (parent.inputs if parent else []) if i.get("dataset") not in touched]
    artifacts = drop_dataset_artifacts(parent.artifacts if parent else {}, touched)
    return VersionDraft(operation, merged, tables, kept_inputs + inputs, config_hash(merged), artifacts)


def drop_dataset_artifacts(artifacts: dict[str, Any], datasets: set[str]) -> dict[str, Any]:
    """Artifacts with every trace of `datasets` removed (their frames were replaced: re-derive them)."""
    out = copy.deepcopy(artifacts)

    def kept(path: str) -> bool:
        return not any(f"/dataset={d}/" in path for d in datasets)

    for enc in out.get("embeddings", {}).values():
        enc["files"] = {f: d for f, d in enc.get("files", {}).items() if d not in datasets}
        enc["outputs"] = [p for p in enc.get("outputs", []) if kept(p)]
    for idx in out.get("index", {}).values():
        idx["datasets"] = {d: v for d, v in idx.get("datasets", {}).items() if d not in datasets}
        idx["outputs"] = [p for p in idx.get("outputs", []) if kept(p)]
        idx["built_from"] = [p for p in idx.get("built_from", []) if kept(p)]
    return out


def add_files(
    parent: Version, operation: str, files: list[FileEntry], artifacts: dict[str, Any],
    drop: Optional[Callable[[FileEntry], bool]] = None,
) -> VersionDraft:
    """The parent plus new files (and minus those `drop` selects), with updated artifacts."""
    tables: dict[str, list[FileEntry]] = {}
    for table, entries in parent.tables.items():
        tables[table] = [e for e in entries if not (drop and drop(e))]
    for e in files:
        tables.setdefault(e.table, []).append(e)
    return VersionDraft(operation, dict(parent.datasets), tables, list(parent.inputs), parent.config_hash, artifacts)


def config_hash(datasets: dict[str, dict[str, Any]]) -> str:
    """Hash of the specs (adapter config) of every dataset in a version."""
    blob = json.dumps(sorted((name, d.get("spec_hash", "")) for name, d in datasets.items()))
    return hashlib.sha256(blob.encode()).hexdigest()
