"""DuckDB over one lake version: a view per table, plus `datasets` (from the manifest),
`local_index_stats` and `versions` (the lineage).

Two kinds of connection:
- `connect`: for the project's own SQL (publish, verify, reports): views read the version's Parquet
  files directly.
- `query` (what `rtcache query` runs): a user's SQL, read-only and sandboxed. Exactly one SELECT
  statement; the tables are Arrow datasets over the version's files, registered by the project, so
  the SQL names no path; DuckDB's file system access is off (no read or write of any file, no
  ATTACH, COPY, EXPORT, no extension installed or loaded, no temp folder) and its configuration
  locked; it is bounded in memory, time and rows fetched."""

from __future__ import annotations

import base64
import math
import os
import threading
from pathlib import Path
from typing import Any, Optional

import duckdb
import pyarrow as pa

from catalog.sql import sql_string_list
from catalog.versions import Version, get_version, list_versions, require_readable
from lake.files import lake_dir
from schemas.errors import RTCacheError
from schemas.lake import DATASETS, LAKE_TABLES


def _duckdb_compatible(schema: pa.Schema) -> pa.Schema:
    """DuckDB reads float16 Parquet as FLOAT but cannot register float16 Arrow: widen for empty views."""

    def widen(arrow_type: pa.DataType) -> pa.DataType:
        if pa.types.is_float16(arrow_type):
            return pa.float32()
        if pa.types.is_list(arrow_type):
            return pa.list_(widen(arrow_type.value_type))
        if pa.types.is_fixed_size_list(arrow_type):
            return pa.list_(widen(arrow_type.value_type), arrow_type.list_size)
        return arrow_type

    return pa.schema([pa.field(f.name, widen(f.type)) for f in schema])


def datasets_table(version: Version) -> pa.Table:
    rows = []
    for name, record in version.datasets.items():
        fields_of = record.to_dict()
        rows.append({f.name: fields_of.get(f.name) if f.name != "dataset" else name for f in DATASETS})
    return pa.Table.from_pylist(rows, schema=DATASETS)


LOCAL_INDEX_STATS = pa.schema(
    [
        ("dataset", pa.string()),
        ("camera", pa.string()),
        ("encoder", pa.string()),
        ("sampling", pa.string()),
        ("seed", pa.int64()),
        ("sample_size", pa.int64()),
        ("frames", pa.int64()),
        ("sampled", pa.int64()),
        ("fraction", pa.float64()),
        ("note", pa.string()),
    ]
)


def local_index_stats_table(version: Version) -> pa.Table:
    """Per dataset (camera null) and camera: what fraction of its frames the local index holds."""
    rows = []
    for enc, idx in version.artifacts.index.items():
        for ds, cams in idx.datasets.items():
            for cam, stats in cams.items():
                rows.append(
                    {
                        "dataset": ds,
                        "camera": None if cam == "_dataset" else cam,
                        "encoder": enc,
                        "sampling": idx.sampling,
                        "seed": idx.seed,
                        "sample_size": idx.sample_size,
                        "frames": stats["frames"],
                        "sampled": stats["rows"],
                        "fraction": stats["fraction"],
                        "note": stats.get("note"),
                    }
                )
    return pa.Table.from_pylist(rows, schema=LOCAL_INDEX_STATS)


def versions_table(root: str | Path) -> pa.Table:
    rows = [
        {
            "id": v.id,
            "seq": v.seq,
            "parent": v.parent,
            "created": v.created,
            "content_hash": v.content_hash,
            "operation": v.operation,
        }
        for v in list_versions(root)
    ]
    schema = pa.schema(
        [
            ("id", pa.string()),
            ("seq", pa.int64()),
            ("parent", pa.string()),
            ("created", pa.string()),
            ("content_hash", pa.string()),
            ("operation", pa.string()),
        ]
    )
    return pa.Table.from_pylist(rows, schema=schema)


def connect(root: str | Path, version: Optional[str] = None) -> tuple[duckdb.DuckDBPyConnection, Version]:
    """An in-memory DuckDB connection whose views show the given (default: current) version."""
    readable = require_readable(get_version(root, version))
    con = duckdb.connect(":memory:")
    lake = lake_dir(root)
    for table, schema in LAKE_TABLES.items():
        files = [str(lake / e.path) for e in readable.files(table)]
        missing = [f for f in files if not Path(f).is_file()]
        if missing:
            raise RTCacheError(f"{missing[0]}: file of version {readable.id} is missing from the lake")
        if files:
            con.execute(f"CREATE VIEW {table} AS SELECT * FROM read_parquet({sql_string_list(files)}, hive_partitioning = false)")
        else:
            con.register(f"_empty_{table}", _duckdb_compatible(schema).empty_table())
            con.execute(f"CREATE VIEW {table} AS SELECT * FROM _empty_{table}")
    con.register("_datasets", datasets_table(readable))
    con.execute("CREATE VIEW datasets AS SELECT * FROM _datasets")
    con.register("_local_index_stats", local_index_stats_table(readable))
    con.execute("CREATE VIEW local_index_stats AS SELECT * FROM _local_index_stats")
    con.register("_versions", versions_table(root))
    con.execute("CREATE VIEW versions AS SELECT * FROM _versions")
    return con, readable


SANDBOX = {
    "enable_external_access": False,  # no file, no network: the tables are registered Arrow datasets
    "temp_directory": "",  # nothing spills to disk (DuckDB's default, $CWD/.tmp, would be a folder a query sees)
    "autoinstall_known_extensions": False,
    "autoload_known_extensions": False,
    "allow_community_extensions": False,
    "lock_configuration": True,  # no SET can undo the above
}
ALLOWED_STATEMENTS = ("SELECT",)


def _one_line(exc: Exception, limit: int = 300) -> str:
    """DuckDB's message on one line, without the query excerpt it appends ("LINE 1: ..."), cut at a
    word boundary (a URL or an identifier is shown whole or not at all)."""
    text = str(exc).split("\n\nLINE ")[0].split("\nLINE ")[0]
    text = " ".join(text.split())
    if len(text) <= limit:
        return text
    cut = text.rfind(" ", 0, limit - 2)
    return text[: cut if cut > limit // 2 else limit - 2] + " …"


def check_read_only(sql: str) -> None:
    """Exactly one statement, and a SELECT (WITH, FROM-first, DESCRIBE, SUMMARIZE are SELECTs)."""
    try:
        statements = duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        raise RTCacheError(f"query refused: {_one_line(exc)}") from None
    if len(statements) != 1:
        raise RTCacheError(f"query refused: one statement at a time (got {len(statements)})")
    kind = statements[0].type.name
    if kind not in ALLOWED_STATEMENTS:
        raise RTCacheError(f"query refused: {kind} statements are not allowed; rtcache query is read-only (SELECT only)")


def _arrow_table(lake: Path, files: list, schema: pa.Schema):
    """The version's files of one table as an Arrow dataset DuckDB can scan (float16 widened)."""
    import pyarrow.dataset as ds

    compatible = _duckdb_compatible(schema)
    if not files:
        return compatible.empty_table()
    return ds.dataset([str(lake / e.path) for e in files], schema=compatible, format="parquet")


def sandboxed(root: str | Path, version: Optional[str] = None) -> tuple[duckdb.DuckDBPyConnection, Version]:
    """A connection for untrusted SQL over one version: registered Arrow tables, no file access."""
    readable = require_readable(get_version(root, version))
    lake = lake_dir(root)
    missing = [str(lake / e.path) for t in LAKE_TABLES for e in readable.files(t) if not (lake / e.path).is_file()]
    if missing:
        raise RTCacheError(f"{missing[0]}: file of version {readable.id} is missing from the lake (rtcache verify --lake)")
    con = duckdb.connect(":memory:", config={**SANDBOX, "memory_limit": query_memory_limit()})
    for table, schema in LAKE_TABLES.items():
        con.register(table, _arrow_table(lake, readable.files(table), schema))
    con.register("datasets", datasets_table(readable))
    con.register("local_index_stats", local_index_stats_table(readable))
    con.register("versions", versions_table(root))
    return con, readable


QUERY_MEMORY_ENV = "RTCACHE_QUERY_MEMORY"  # DuckDB's memory_limit for a user's query (default 2GB)
DEFAULT_QUERY_TIMEOUT_S = 60.0
DEFAULT_QUERY_LIMIT = 10_000


def query_memory_limit() -> str:
    return os.environ.get(QUERY_MEMORY_ENV, "2GB")


def query(
    root: str | Path,
    sql: str,
    version: Optional[str] = None,
    limit: int = 0,
    timeout_s: float = DEFAULT_QUERY_TIMEOUT_S,
) -> pa.Table:
    """Run one read-only SELECT on a version's tables, sandboxed and bounded: DuckDB's memory limit
    ($RTCACHE_QUERY_MEMORY, nothing spilled to disk), interrupted after `timeout_s` (0: never), and
    with `limit` > 0 at most limit + 1 rows fetched (one more than asked tells the caller it was cut).
    Refusals, SQL errors and the bounds come back as one-line RTCacheErrors."""
    check_read_only(sql)
    con, _ = sandboxed(root, version)
    timer = threading.Timer(timeout_s, con.interrupt) if timeout_s > 0 else None
    if timer:
        timer.daemon = True
        timer.start()
    try:
        rel = con.sql(sql)
        if rel is None:
            return pa.table({})
        return (rel.limit(limit + 1) if limit > 0 else rel).to_arrow_table()
    except duckdb.InterruptException:
        raise RTCacheError(f"query stopped after {timeout_s:g} s (--timeout; 0 for none)") from None
    except duckdb.OutOfMemoryException:
        raise RTCacheError(
            f"query needs more memory than its limit of {query_memory_limit()} (${QUERY_MEMORY_ENV}); "
            "aggregate, filter or LIMIT it"
        ) from None
    except duckdb.Error as exc:
        raise RTCacheError(f"query failed: {_one_line(exc)}") from None
    except MemoryError:
        raise RTCacheError("query result does not fit in memory: aggregate, filter or lower --limit") from None
    finally:
        if timer:
            timer.cancel()
        con.close()


def jsonable(value: Any) -> Any:
    """Row values as JSON: binary as base64, non-finite floats as null."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(value)).decode("ascii")
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


def rows_as_json(table: pa.Table) -> list[dict[str, Any]]:
    return [jsonable(row) for row in table.to_pylist()]
