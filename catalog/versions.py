"""Dataset versions: one immutable JSON manifest per commit, listing every Parquet file of every
table. Writing the manifest (an atomic rename, under a lock) is the commit: until then nothing new is
visible, and the newest manifest is the current version.

Why not Iceberg: a lake version spans several tables (episodes, steps, frames, quarantine,
embeddings and indexes) that must change together, and pyiceberg commits one table at a time; a
manifest over immutable Parquet gives multi-table atomic versions with no extra service or catalog."""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Sequence

from catalog.artifacts import Artifacts, DatasetRecord
from lake.faults import kill_point
from lake.files import FileEntry, lake_dir
from schemas.errors import RTCacheError
from schemas.lake import LAKE_SCHEMA_VERSION, LAKE_TABLES

VERSIONS_DIR = "versions"


@dataclass
class Version:
    """One committed state of the lake."""

    id: str
    seq: int
    parent: Optional[str]
    created: str
    content_hash: str
    operation: str
    config_hash: str
    inputs: list[dict[str, Any]]
    datasets: dict[str, DatasetRecord]
    tables: dict[str, list[FileEntry]]
    schema_version: str = LAKE_SCHEMA_VERSION
    artifacts: Artifacts = field(default_factory=Artifacts)
    # the files the artifacts name (ANN segments, sample sidecars): size and checksum, table = "ann" | "index"
    artifact_files: list[FileEntry] = field(default_factory=list)

    def files(self, table: str) -> list[FileEntry]:
        return list(self.tables.get(table, []))

    def all_files(self) -> list[FileEntry]:
        """Every file the version lists: its tables' and its artifacts'."""
        return [e for t in sorted(self.tables) for e in self.tables[t]] + list(self.artifact_files)

    def counts(self) -> dict[str, int]:
        return {t: sum(e.rows for e in self.tables.get(t, [])) for t in self.tables}

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "seq": self.seq,
            "parent": self.parent,
            "created": self.created,
            "content_hash": self.content_hash,
            "operation": self.operation,
            "config_hash": self.config_hash,
            "schema_version": self.schema_version,
            "inputs": self.inputs,
            "datasets": {name: rec.to_dict() for name, rec in self.datasets.items()},
            "counts": self.counts(),
            "tables": {t: [e.to_dict() for e in entries] for t, entries in self.tables.items()},
            "artifacts": self.artifacts.to_dict(),
            "artifact_files": [e.to_dict() for e in self.artifact_files],
        }

    def summary(self) -> dict[str, Any]:
        """What `rtcache versions` shows: lineage, hashes, inputs and counts (no file lists)."""
        doc = self.to_dict()
        doc.pop("tables")
        doc.pop("artifact_files")
        return doc

    @staticmethod
    def from_dict(doc: dict[str, Any]) -> "Version":
        return Version(
            id=doc["id"],
            seq=int(doc["seq"]),
            parent=doc.get("parent"),
            created=doc["created"],
            content_hash=doc["content_hash"],
            operation=doc.get("operation", ""),
            config_hash=doc.get("config_hash", ""),
            inputs=doc.get("inputs", []),
            datasets={name: DatasetRecord.from_dict(rec) for name, rec in doc.get("datasets", {}).items()},
            tables={t: [FileEntry.from_dict(e) for e in entries] for t, entries in doc.get("tables", {}).items()},
            schema_version=doc.get("schema_version", "?"),
            artifacts=Artifacts.from_dict(doc.get("artifacts")),
            artifact_files=[FileEntry.from_dict(e) for e in doc.get("artifact_files", [])],
        )


def content_hash(dataset_hashes: dict[str, str], artifacts: Optional[dict[str, Any]] = None) -> str:
    """A version's content hash: derived from each dataset's input hash (its inputs, its spec and the
    schema version) and the config of its derived artifacts (embeddings, indexes), so the same inputs
    and config give the same hash on any root, in any order."""
    blob = json.dumps(
        {"schema": LAKE_SCHEMA_VERSION, "datasets": dict(sorted(dataset_hashes.items())), "artifacts": artifacts or {}},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def _versions_dir(root: str | Path) -> Path:
    return lake_dir(root) / VERSIONS_DIR


def _read_manifest(path: Path) -> Version:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RTCacheError(f"{path}: unreadable version manifest: {exc}") from None
    try:
        return Version.from_dict(data)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise RTCacheError(f"{path}: malformed version manifest: {type(exc).__name__}: {str(exc)[:120]}") from None


def require_readable(version: Version) -> Version:
    """A version written under another lake schema is listed (lineage) but not read: its files hold
    other columns. Re-ingesting its sources makes a version of this schema."""
    if version.schema_version != LAKE_SCHEMA_VERSION:
        raise RTCacheError(
            f"version {version.id} is lake schema {version.schema_version}; this code reads schema {LAKE_SCHEMA_VERSION}: "
            f"re-ingest its sources (rtcache ingest / rtcache build) to make a version of this schema"
        )
    return version


def list_versions(root: str | Path) -> list[Version]:
    """All committed versions, oldest first."""
    versions_dir = _versions_dir(root)
    if not versions_dir.is_dir():
        return []
    return [_read_manifest(p) for p in sorted(versions_dir.glob("[0-9]*.json"))]


def current_version(root: str | Path) -> Optional[Version]:
    versions_dir = _versions_dir(root)
    if not versions_dir.is_dir():
        return None
    paths = sorted(versions_dir.glob("[0-9]*.json"))
    return _read_manifest(paths[-1]) if paths else None


def no_lake_message(root: str | Path) -> str:
    """Why ROOT holds no lake, with the lake a user probably meant: ROOT missing, a lake one level
    up or down (`--root lake2/lake` for `lake2`, the folder above a root)."""
    root = Path(root)
    if not root.exists():
        return f"{root}: no such folder (no lake here)"
    found = [c for c in (root.parent, *sorted(p for p in root.iterdir() if p.is_dir())) if _versions_dir(c).is_dir()]
    if root.name == "lake" and (root / VERSIONS_DIR).is_dir():
        found.insert(0, root.parent)
    hint = f"; did you mean --root {found[0]}?" if found else ""
    return f"{root}: no lake here (no {lake_dir(root).name}/{VERSIONS_DIR} folder){hint}"


def get_version(root: str | Path, ref: Optional[str] = None) -> Version:
    """A version by id (`v3`), sequence number, or content-hash prefix; the current one by default."""
    if ref is None:
        version = current_version(root)
        if version is None:
            if _versions_dir(root).is_dir():
                raise RTCacheError(f"{lake_dir(root)}: no lake version yet (run `rtcache ingest` first)")
            raise RTCacheError(no_lake_message(root) + " (run `rtcache ingest` to make one)")
        return version
    versions = list_versions(root)
    for version in versions:
        if ref in (version.id, str(version.seq)):
            return version
    matches = [version for version in versions if len(ref) >= 6 and version.content_hash.startswith(ref)]
    if matches:
        return matches[-1]
    raise RTCacheError(f"{lake_dir(root)}: no version {ref!r} (have: {', '.join(version.id for version in versions) or 'none'})")


@contextlib.contextmanager
def commit_lock(root: str | Path, timeout_s: float = 600.0) -> Iterator[None]:
    """An exclusive lock on the lake's commits; a second committer waits (up to timeout_s)."""
    lake = lake_dir(root)
    lake.mkdir(parents=True, exist_ok=True)
    with open(lake / ".commit.lock", "a+") as lock:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise RTCacheError(f"{lake}: another commit holds the lock for over {timeout_s:.0f} s") from None
                time.sleep(0.05)
        try:
            yield
        finally:
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w") as out:
        out.write(text)
        out.flush()
        os.fsync(out.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


@dataclass
class VersionDraft:
    """What a commit wants to write, computed from the parent inside the commit lock."""

    operation: str
    datasets: dict[str, DatasetRecord]
    tables: dict[str, list[FileEntry]]
    inputs: list[dict[str, Any]]
    config_hash: str
    artifacts: Artifacts = field(default_factory=Artifacts)
    artifact_files: list[FileEntry] = field(default_factory=list)  # entries of artifact files the writer hashed


def artifact_entries(lake: Path, parent: Optional[Version], draft: VersionDraft) -> list[FileEntry]:
    """The size and checksum of every file the draft's artifacts name: the parent's record for a
    file it carries over, the writer's for one hashed as it was written, else read once now (a
    small sidecar, an append's segment, or a manifest from before checksums)."""
    from lake.checksums import file_sha256

    known = {e.path: e for e in (parent.artifact_files if parent else [])}
    known.update({e.path: e for e in draft.artifact_files})
    out = []
    for path, (kind, dataset) in sorted(draft.artifacts.file_paths().items()):
        entry = known.get(path)
        if entry is None:
            full = lake / path
            if not full.is_file():
                raise RTCacheError(f"refusing the commit: {full}: missing ({kind} file of dataset {dataset!r})")
            entry = FileEntry(kind, dataset, path, 0, full.stat().st_size, file_sha256(full))
        out.append(FileEntry(kind, dataset, path, entry.rows, entry.bytes, entry.sha256))
    return out


def commit_version(root: str | Path, build: Callable[[Optional[Version]], Optional[VersionDraft]]) -> tuple[Version, bool]:
    """Commit the draft that `build(parent)` returns, as the new current version.

    `build` runs under the lock with the current version as parent, so concurrent committers each
    see the other's result. Returns (version, created); when the draft's content hash equals the
    parent's (or build returns None) nothing is written and the parent is returned."""
    with commit_lock(root):
        parent = current_version(root)
        draft = build(parent)
        if draft is None:
            if parent is None:
                raise RTCacheError("nothing to commit")
            return parent, False
        chash = content_hash({name: rec.input_hash for name, rec in draft.datasets.items()}, draft.artifacts.to_dict())
        if parent is not None and parent.content_hash == chash:
            return parent, False
        seq = (parent.seq + 1) if parent else 1
        tables = {t: sorted(draft.tables.get(t, []), key=lambda e: e.path) for t in sorted(set(LAKE_TABLES) | set(draft.tables))}
        if parent is not None and parent.schema_version != LAKE_SCHEMA_VERSION:
            carried = {e.path for es in parent.tables.values() for e in es} & {e.path for es in tables.values() for e in es}
            if carried:
                require_readable(parent)  # never a version mixing two schemas' files
        artifact_files = artifact_entries(lake_dir(root), parent, draft)
        check_draft(root, parent, draft, tables, artifact_files)
        version = Version(
            id=f"v{seq}",
            seq=seq,
            parent=parent.id if parent else None,
            created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
            content_hash=chash,
            operation=draft.operation,
            config_hash=draft.config_hash,
            inputs=draft.inputs,
            datasets=dict(sorted(draft.datasets.items())),
            tables=tables,
            artifacts=draft.artifacts,
            artifact_files=artifact_files,
        )
        versions_dir = _versions_dir(root)
        versions_dir.mkdir(parents=True, exist_ok=True)
        kill_point("commit:before-manifest")
        _atomic_write(versions_dir / f"{seq:06d}.json", json.dumps(version.to_dict(), indent=1))
        return version, True


COMMIT_HASH_BUDGET_ENV = "RTCACHE_COMMIT_HASH_MB"  # carried-over bytes a commit re-hashes in full (default 1024)


def check_draft(
    root: str | Path,
    parent: Optional[Version],
    draft: VersionDraft,
    tables: dict[str, list[FileEntry]],
    artifact_files: Sequence[FileEntry] = (),
) -> None:
    """Refuse a draft that lists a missing or changed file, or breaks a key invariant of a dataset
    it touched (catalog/invariants.py); the current version stays as it was.

    Every listed file is checked for its size; the files carried over from the parent are also
    re-hashed in full when they total at most $RTCACHE_COMMIT_HASH_MB (1024) MB, else their
    Parquet footers are read (row counts): a larger lake's full check is `rtcache verify --lake`.
    New files were hashed as they were written."""
    from catalog.invariants import ann_problems, checksum_damage, file_damage, footer_damage, key_violations, touched_datasets

    lake = lake_dir(root)
    entries = [e for t in sorted(tables) for e in tables[t]] + list(artifact_files)
    damage = file_damage(lake, entries)
    if not damage and parent is not None:
        before = {(e.path, e.sha256) for e in parent.all_files()}
        carried = [e for e in entries if (e.path, e.sha256) in before]
        budget = float(os.environ.get(COMMIT_HASH_BUDGET_ENV, "1024")) * 1e6
        if sum(e.bytes for e in carried) <= budget:
            damage = checksum_damage(lake, carried)
        else:
            damage = footer_damage(lake, [e for e in carried if e.path.endswith(".parquet")])
    if damage:
        first = damage[0]
        record = draft.datasets.get(first.dataset)
        source = record.source if record else None
        hint = (
            f"; re-ingest it to repair the dataset (rtcache ingest --source {source}, or rtcache ingest --repair)"
            if source
            else ""
        )
        more = f" (and {len(damage) - 1} more damaged files)" if len(damage) > 1 else ""
        raise RTCacheError(f"refusing the commit: {first.message()}{more}{hint}")
    touched = touched_datasets(parent.tables if parent else {}, tables)
    violations = key_violations(lake, tables, touched)
    old_ann = parent.artifacts.ann if parent else {}
    ann_changed = {
        ds
        for enc, ann in draft.artifacts.ann.items()
        for ds, segs in ann.datasets.items()
        if enc not in old_ann or old_ann[enc].datasets.get(ds) != segs
    }
    ann_violations, ann_damage = ann_problems(lake, tables, draft.artifacts, touched | ann_changed)
    if ann_damage:
        raise RTCacheError(f"refusing the commit: {ann_damage[0].message()}")
    violations += ann_violations
    if violations:
        more = f" (and {len(violations) - 1} more violations)" if len(violations) > 1 else ""
        raise RTCacheError(f"refusing the commit: {violations[0].message()}{more}")


def diff_versions(older: Version, newer: Version) -> dict[str, Any]:
    """What changed from version `older` to `newer`: datasets (added, removed, counts that moved), inputs,
    files per table, and derived artifacts (encoders, index parameters)."""
    keys = (
        "status",
        "episodes_in",
        "episodes_ingested",
        "episodes_quarantined",
        "episodes_filtered",
        "steps",
        "frames",
        "input_hash",
    )
    changed = {}
    for name in sorted(set(older.datasets) & set(newer.datasets)):
        record_a, record_b = older.datasets[name].to_dict(), newer.datasets[name].to_dict()
        delta = {k: {"from": record_a.get(k), "to": record_b.get(k)} for k in keys if record_a.get(k) != record_b.get(k)}
        if delta:
            changed[name] = delta
    tables = {}
    for table in sorted(set(older.tables) | set(newer.tables)):
        files_a = {e.path: e for e in older.files(table)}
        files_b = {e.path: e for e in newer.files(table)}
        added, removed = sorted(set(files_b) - set(files_a)), sorted(set(files_a) - set(files_b))
        if added or removed:
            tables[table] = {
                "files_added": len(added),
                "files_removed": len(removed),
                "rows_from": sum(e.rows for e in files_a.values()),
                "rows_to": sum(e.rows for e in files_b.values()),
            }

    def input_keys(version: Version) -> set[tuple]:
        return {(i.get("dataset"), i.get("path"), tuple(s.get("sha256") for s in i.get("shards", []))) for i in version.inputs}

    def artifact_view(version: Version) -> dict[str, Any]:
        emb = {
            k: {"dim": x.dim, "weights_hash": x.weights_hash, "files": len(x.files)}
            for k, x in version.artifacts.embeddings.items()
        }
        idx = {
            k: {
                "sample_size": x.sample_size,
                "sampling": x.sampling,
                "seed": x.seed,
                "clusters": x.clusters,
                "outputs": len(x.outputs),
            }
            for k, x in version.artifacts.index.items()
        }
        return {"embeddings": emb, "index": idx}

    inputs_a, inputs_b = input_keys(older), input_keys(newer)
    artifacts_a, artifacts_b = artifact_view(older), artifact_view(newer)
    return {
        "from": older.id,
        "to": newer.id,
        "content_hash": {"from": older.content_hash, "to": newer.content_hash},
        "config_hash_changed": older.config_hash != newer.config_hash,
        "datasets_added": sorted(set(newer.datasets) - set(older.datasets)),
        "datasets_removed": sorted(set(older.datasets) - set(newer.datasets)),
        "datasets_changed": changed,
        "inputs_added": [{"dataset": d, "path": p} for d, p, _ in sorted(inputs_b - inputs_a)],
        "inputs_removed": [{"dataset": d, "path": p} for d, p, _ in sorted(inputs_a - inputs_b)],
        "tables": tables,
        "artifacts": {k: {"from": artifacts_a[k], "to": artifacts_b[k]} for k in artifacts_a if artifacts_a[k] != artifacts_b[k]},
    }
