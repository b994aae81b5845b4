"""Dataset versions: one immutable JSON manifest per commit, listing every Parquet file of every
table. Writing the manifest (an atomic rename, under a lock) is the commit: until then nothing new is
visible, and the newest manifest is the current version.

Why not Iceberg: a lake version spans several tables (episodes, steps, frames, quarantine and, later,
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
from typing import Any, Callable, Iterator, Optional

from catalog.faults import kill_point
from schemas.errors import RTCacheError
from schemas.lake import LAKE_SCHEMA_VERSION, LAKE_TABLES
from warehouse.lake import FileEntry, lake_dir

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
    datasets: dict[str, dict[str, Any]]
    tables: dict[str, list[FileEntry]]
    schema_version: str = LAKE_SCHEMA_VERSION
    artifacts: dict[str, Any] = field(default_factory=dict)

    def files(self, table: str) -> list[FileEntry]:
        return list(self.tables.get(table, []))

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
            "datasets": self.datasets,
            "counts": self.counts(),
            "tables": {t: [e.to_dict() for e in entries] for t, entries in self.tables.items()},
            "artifacts": self.artifacts,
        }

    def summary(self) -> dict[str, Any]:
        """What `rtcache versions` shows: lineage, hashes, inputs and counts (no file lists)."""
        d = self.to_dict()
        d.pop("tables")
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "Version":
        return Version(
            id=d["id"],
            seq=int(d["seq"]),
            parent=d.get("parent"),
            created=d["created"],
            content_hash=d["content_hash"],
            operation=d.get("operation", ""),
            config_hash=d.get("config_hash", ""),
            inputs=d.get("inputs", []),
            datasets=d.get("datasets", {}),
            tables={t: [FileEntry.from_dict(e) for e in entries] for t, entries in d.get("tables", {}).items()},
            schema_version=d.get("schema_version", "?"),
            artifacts=d.get("artifacts", {}),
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


def _read(path: Path) -> Version:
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
    d = _versions_dir(root)
    if not d.is_dir():
        return []
    return [_read(p) for p in sorted(d.glob("[0-9]*.json"))]


def current_version(root: str | Path) -> Optional[Version]:
    d = _versions_dir(root)
    if not d.is_dir():
        return None
    paths = sorted(d.glob("[0-9]*.json"))
    return _read(paths[-1]) if paths else None


def get_version(root: str | Path, ref: Optional[str] = None) -> Version:
    """A version by id (`v3`), sequence number, or content-hash prefix; the current one by default."""
    if ref is None:
        v = current_version(root)
        if v is None:
            raise RTCacheError(f"{lake_dir(root)}: no lake version yet (run `rtcache ingest` first)")
        return v
    versions = list_versions(root)
    for v in versions:
        if ref in (v.id, str(v.seq)):
            return v
    matches = [v for v in versions if len(ref) >= 6 and v.content_hash.startswith(ref)]
    if matches:
        return matches[-1]
    raise RTCacheError(f"{lake_dir(root)}: no version {ref!r} (have: {', '.join(v.id for v in versions) or 'none'})")


@contextlib.contextmanager
def commit_lock(root: str | Path, timeout_s: float = 600.0) -> Iterator[None]:
    """An exclusive lock on the lake's commits; a second committer waits (up to timeout_s)."""
    lake = lake_dir(root)
    lake.mkdir(parents=True, exist_ok=True)
    with open(lake / ".commit.lock", "a+") as f:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise RTCacheError(f"{lake}: another commit holds the lock for over {timeout_s:.0f} s") from None
                time.sleep(0.05)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@dataclass
class VersionDraft:
    """What a commit wants to write, computed from the parent inside the commit lock."""

    operation: str
    datasets: dict[str, dict[str, Any]]
    tables: dict[str, list[FileEntry]]
    inputs: list[dict[str, Any]]
    config_hash: str
    artifacts: dict[str, Any] = field(default_factory=dict)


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
        chash = content_hash({name: d["input_hash"] for name, d in draft.datasets.items()}, draft.artifacts)
        if parent is not None and parent.content_hash == chash:
            return parent, False
        seq = (parent.seq + 1) if parent else 1
        tables = {t: sorted(draft.tables.get(t, []), key=lambda e: e.path) for t in sorted(set(LAKE_TABLES) | set(draft.tables))}
        if parent is not None and parent.schema_version != LAKE_SCHEMA_VERSION:
            carried = {e.path for es in parent.tables.values() for e in es} & {e.path for es in tables.values() for e in es}
            if carried:
                require_readable(parent)  # never a version mixing two schemas' files
        check_draft(root, parent, draft, tables)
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
        )
        d = _versions_dir(root)
        d.mkdir(parents=True, exist_ok=True)
        kill_point("commit:before-manifest")
        _atomic_write(d / f"{seq:06d}.json", json.dumps(version.to_dict(), indent=1))
        return version, True


def check_draft(root: str | Path, parent: Optional[Version], draft: VersionDraft, tables: dict[str, list[FileEntry]]) -> None:
    """Refuse a draft that lists a missing or changed file, or breaks a key invariant of a dataset
    it touched (catalog/invariants.py); the current version stays as it was."""
    from catalog.invariants import ann_problems, file_damage, key_violations, touched_datasets

    lake = lake_dir(root)
    damage = file_damage(lake, tables)
    if damage:
        first = damage[0]
        source = draft.datasets.get(first.dataset, {}).get("source")
        hint = f"; re-ingest it to repair the dataset (rtcache ingest --source {source})" if source else ""
        more = f" (and {len(damage) - 1} more damaged files)" if len(damage) > 1 else ""
        raise RTCacheError(f"refusing the commit: {first.message()}{more}{hint}")
    touched = touched_datasets(parent.tables if parent else {}, tables)
    violations = key_violations(lake, tables, touched)
    old_ann = parent.artifacts.get("ann", {}) if parent else {}
    ann_changed = {ds for enc, ann in draft.artifacts.get("ann", {}).items() for ds, rec in ann.get("datasets", {}).items()
                   if old_ann.get(enc, {}).get("datasets", {}).get(ds) != rec}
    ann_violations, ann_damage = ann_problems(lake, tables, draft.artifacts, touched | ann_changed)
    if ann_damage:
        raise RTCacheError(f"refusing the commit: {ann_damage[0].message()}")
    violations += ann_violations
    if violations:
        more = f" (and {len(violations) - 1} more violations)" if len(violations) > 1 else ""
        raise RTCacheError(f"refusing the commit: {violations[0].message()}{more}")


def diff_versions(a: Version, b: Version) -> dict[str, Any]:
    """What changed from version `a` to `b`: datasets (added, removed, counts that moved), inputs,
    files per table, and derived artifacts (encoders, index parameters)."""
    keys = ("status", "episodes_in", "episodes_ingested", "episodes_quarantined", "episodes_filtered", "steps", "frames", "input_hash")
    changed = {}
    for name in sorted(set(a.datasets) & set(b.datasets)):
        da, db = a.datasets[name], b.datasets[name]
        delta = {k: {"from": da.get(k), "to": db.get(k)} for k in keys if da.get(k) != db.get(k)}
        if delta:
            changed[name] = delta
    tables = {}
    for t in sorted(set(a.tables) | set(b.tables)):
        fa = {e.path: e for e in a.files(t)}
        fb = {e.path: e for e in b.files(t)}
        added, removed = sorted(set(fb) - set(fa)), sorted(set(fa) - set(fb))
        if added or removed:
            tables[t] = {"files_added": len(added), "files_removed": len(removed),
                         "rows_from": sum(e.rows for e in fa.values()), "rows_to": sum(e.rows for e in fb.values())}

    def input_keys(v: Version) -> set[tuple]:
        return {(i.get("dataset"), i.get("path"), tuple(s.get("sha256") for s in i.get("shards", []))) for i in v.inputs}

    def artifact_view(v: Version) -> dict[str, Any]:
        emb = {k: {"dim": x.get("dim"), "weights_hash": x.get("weights_hash"), "files": len(x.get("files", {}))}
               for k, x in v.artifacts.get("embeddings", {}).items()}
        idx = {k: {p: x.get(p) for p in ("sample_size", "sampling", "seed", "clusters")} | {"outputs": len(x.get("outputs", []))}
               for k, x in v.artifacts.get("index", {}).items()}
        return {"embeddings": emb, "index": idx}

    ia, ib = input_keys(a), input_keys(b)
    va, vb = artifact_view(a), artifact_view(b)
    return {
        "from": a.id, "to": b.id, "content_hash": {"from": a.content_hash, "to": b.content_hash},
        "config_hash_changed": a.config_hash != b.config_hash,
        "datasets_added": sorted(set(b.datasets) - set(a.datasets)),
        "datasets_removed": sorted(set(a.datasets) - set(b.datasets)),
        "datasets_changed": changed,
        "inputs_added": [{"dataset": d, "path": p} for d, p, _ in sorted(ib - ia)],
        "inputs_removed": [{"dataset": d, "path": p} for d, p, _ in sorted(ia - ib)],
        "tables": tables,
        "artifacts": {k: {"from": va[k], "to": vb[k]} for k in va if va[k] != vb[k]},
    }
