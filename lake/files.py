"""The lake's files: immutable Parquet, partitioned by dataset, staged then moved into place.

A file only becomes visible when a version manifest (catalog/versions.py) lists it, so files left by
a crashed run are never read."""

from __future__ import annotations

import hashlib
import os
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Iterable

import pyarrow as pa
import pyarrow.parquet as pq

from lake.checksums import HashingFile, file_sha256
from lake.vectors import LAYOUT as VECTOR_LAYOUT
from lake.vectors import check_written
from schemas.lake import LAKE_TABLES
from schemas.names import check_name, inside


@dataclass(frozen=True)
class FileEntry:
    """One Parquet file of one table and dataset; `path` is relative to the lake directory."""

    table: str
    dataset: str
    path: str
    rows: int
    bytes: int
    sha256: str = ""  # computed while the file was written (lake/checksums.py); "" in older manifests

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(doc: dict) -> "FileEntry":
        return FileEntry(
            doc["table"], doc["dataset"], doc["path"], int(doc["rows"]), int(doc["bytes"]), str(doc.get("sha256") or "")
        )

    def moved(self, path: str) -> "FileEntry":
        return replace(self, path=path)


def entry_of(lake: str | Path, table: str, dataset: str, rel: str, rows: int) -> FileEntry:
    """The entry of a file already written under the lake by a writer that could not hash it as it
    wrote (it is read once, from the page cache)."""
    path = Path(lake) / rel
    return FileEntry(table, dataset, rel, int(rows), path.stat().st_size, file_sha256(path))


INCOMPRESSIBLE = {"jpeg", "vector"}
IN_PLACE = {"embeddings", "local_index"}  # tables whose float16 vectors are read in place


def lake_dir(root: str | Path) -> Path:
    return Path(root) / "lake"


def partition_dir(table: str, dataset: str) -> str:
    """data/<table>/dataset=<name>: the dataset name is checked, it must not reach outside."""
    if table not in LAKE_TABLES:
        raise ValueError(f"unknown lake table {table!r}")
    return f"data/{table}/dataset={check_name('dataset', dataset)}"


def write_partition_file(
    lake: str | Path, subdir: str, table: str, dataset: str, columns: dict[str, list], name_key: str
) -> FileEntry:
    """Write one Parquet file of `table` rows under lake/subdir; the name derives from `name_key`
    (the inputs and the episodes it holds), so a retried write lands on the same file."""
    schema = LAKE_TABLES[table]
    arrow = pa.Table.from_pydict({f.name: columns[f.name] for f in schema}, schema=schema)
    name = hashlib.sha1(f"{table}|{dataset}|{name_key}".encode()).hexdigest()[:20]
    rel = f"{subdir}/{partition_dir(table, dataset)}/part-{name}.parquet"
    path = inside(lake, rel)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    size, digest = write_table_file(tmp, table, arrow)
    os.replace(tmp, path)
    return FileEntry(table, dataset, rel, arrow.num_rows, size, digest)


def table_options(table: str, schema: pa.Schema) -> dict:
    """How a lake table's Parquet is written. JPEG bytes and float16 vectors neither compress nor
    repeat, and their min/max say nothing: no compression, dictionaries or statistics for them; zstd
    for everything else. Embeddings and local-index samples: one page a row group, so their vectors
    read in place (lake/vectors.py) and the ANN segments and sample sidecars need no copy of them."""
    plain = [f.name for f in schema if f.name not in INCOMPRESSIBLE]
    options = {
        "compression": {f.name: ("none" if f.name in INCOMPRESSIBLE else "zstd") for f in schema},
        "use_dictionary": plain,
        "write_statistics": plain,
        "row_group_size": 4096 if table == "frames" else 65536,
    }
    return {**options, **VECTOR_LAYOUT} if table in IN_PLACE else options


def write_table_file(path: str | Path, table: str, arrow: pa.Table) -> tuple[int, str]:
    """Write `arrow` as a file of lake table `table` (its options above); an embeddings or local-index
    file is read back through its map and compared (lake/vectors.py `check_written`). Returns (bytes, sha256)."""
    out = write_parquet(path, arrow, **table_options(table, arrow.schema))
    if table in IN_PLACE:
        check_written(Path(path), arrow.column("vector"))
    return out


def write_parquet(path: str | Path, arrow: pa.Table, **options) -> tuple[int, str]:
    """Write a Parquet file, hashing the bytes as they go out (no second read): (bytes, sha256)."""
    with HashingFile(path) as out:
        pq.write_table(arrow, out, **options)
    return out.size, out.digest


def publish_staged(lake: str | Path, staged: Iterable[FileEntry], staging_subdir: str) -> list[FileEntry]:
    """Move staged files under lake/data (same names), fsync'd; returns the entries' new paths."""
    lake = Path(lake)
    out = []
    for entry in staged:
        src = lake / entry.path
        rel = entry.path[len(staging_subdir) + 1 :] if entry.path.startswith(staging_subdir + "/") else entry.path
        dst = lake / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.exists():
            with open(src, "rb") as handle:
                os.fsync(handle.fileno())
            os.replace(src, dst)
        elif not dst.exists():
            raise FileNotFoundError(f"staged file vanished: {src}")
        out.append(entry.moved(rel))
    return out


def remove_staging(lake: str | Path, staging_subdir: str) -> None:
    shutil.rmtree(Path(lake) / staging_subdir, ignore_errors=True)
