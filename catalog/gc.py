"""`rtcache gc`: remove what no version references (files left by a killed run, replaced partitions,
superseded index sidecars) and the staging folders of runs that are gone.

Safe beside running commands: it holds the commit lock while it looks and deletes, and files only
enter lake/data under that lock (each commit moves its staged files in inside it), so an unlisted
file under data/ is never one a commit is about to list. A staging folder is left alone while the
process that made it is alive (its pid is in its name). Every version's files stay, old ones
included: `--version` can still read them."""

from __future__ import annotations

import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from catalog.versions import VERSIONS_DIR, Version, commit_lock, list_versions
from lake.files import lake_dir
from lake.processes import pid_alive

_STAGING_PID = re.compile(r"^(?:fold-)?[0-9]+-([0-9]+)")
_TMP_PID = re.compile(r"\.tmp([0-9]+)$")


@dataclass
class Garbage:
    files: list[str] = field(default_factory=list)  # relative to the lake
    folders: list[str] = field(default_factory=list)
    bytes: int = 0


def _strings(node: Any) -> Iterator[str]:
    if isinstance(node, str):
        yield node
    elif isinstance(node, dict):
        for k, v in node.items():
            yield from _strings(k)
            yield from _strings(v)
    elif isinstance(node, (list, tuple)):
        for v in node:
            yield from _strings(v)


def referenced(version: Version) -> set[str]:
    """Lake-relative paths a version needs: its table files and every file its artifacts name."""
    paths = {e.path for entries in version.tables.values() for e in entries}
    paths |= {s for s in _strings(version.artifacts.to_dict()) if s.startswith("data/")}
    return paths


def _dead_pid(name: str, pattern: re.Pattern) -> bool:
    m = pattern.search(name)
    return bool(m) and not pid_alive(int(m.group(1)))


def find_garbage(root: str | Path) -> Garbage:
    """What gc would remove (call under the commit lock)."""
    lake = lake_dir(root)
    keep: set[str] = set()
    for version in list_versions(root):
        keep |= referenced(version)
    out = Garbage()
    data = lake / "data"
    for path in sorted(data.rglob("*")) if data.is_dir() else []:
        rel = str(path.relative_to(lake))
        if path.is_file() and rel not in keep:
            out.files.append(rel)
            out.bytes += path.stat().st_size
    staging = lake / "staging"
    for folder in sorted(staging.iterdir()) if staging.is_dir() else []:
        if folder.is_dir() and _dead_pid(folder.name, _STAGING_PID):
            out.folders.append(str(folder.relative_to(lake)))
            out.bytes += sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
    versions = lake / VERSIONS_DIR
    for path in sorted(versions.iterdir()) if versions.is_dir() else []:
        if path.name.startswith(".") and _dead_pid(path.name, _TMP_PID):  # a manifest write killed mid-way
            out.files.append(str(path.relative_to(lake)))
            out.bytes += path.stat().st_size
    return out


def _prune_empty(folder: Path) -> None:
    for folder_path in sorted((p for p in folder.rglob("*") if p.is_dir()), key=lambda p: len(p.parts), reverse=True):
        if not any(folder_path.iterdir()):
            folder_path.rmdir()


def collect(root: str | Path, dry_run: bool = False) -> dict[str, Any]:
    """Remove the garbage (or, with dry_run, only list it)."""
    lake = lake_dir(root)
    with commit_lock(root):
        garbage = find_garbage(root)
        if not dry_run:
            for rel in garbage.files:
                (lake / rel).unlink(missing_ok=True)
            for rel in garbage.folders:
                shutil.rmtree(lake / rel, ignore_errors=True)
            if (lake / "data").is_dir():
                _prune_empty(lake / "data")
    return {
        "dry_run": dry_run,
        "files": garbage.files,
        "folders": garbage.folders,
        "bytes": garbage.bytes,
        "removed": 0 if dry_run else len(garbage.files) + len(garbage.folders),
    }
