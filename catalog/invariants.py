"""What every lake version guarantees, checked before a commit makes it current and by `rtcache
verify --lake` on an existing one:

- files: every file the version lists exists, with the size the manifest recorded;
- keys: `(dataset, episode_id)` unique in episodes, `(dataset, episode_id, step_id)` in steps,
  `(dataset, episode_id, step_id, camera)` in frames and, per encoder, in embeddings;
- references: every step has its episode, every frame and every embedding its step;
- ANN segments (artifact "ann", transforms/ann.py): per encoder and dataset, the segments hold as
  many rows as the embeddings files they were built from, and every segment file exists.

A commit checks the keys of the datasets it touched only (an append's cost stays independent of
the memory's size); `verify --lake` checks them all. DuckDB reads only the key columns."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional

from catalog.sql import sql_string_list

KEYS = {
    "episodes": ("dataset", "episode_id"),
    "steps": ("dataset", "episode_id", "step_id"),
    "frames": ("dataset", "episode_id", "step_id", "camera"),
    "embeddings": ("encoder", "dataset", "episode_id", "step_id", "camera"),
}
# (child table, parent table, join columns): every child row needs its parent row
REFERENCES = (
    ("steps", "episodes", ("dataset", "episode_id")),
    ("frames", "steps", ("dataset", "episode_id", "step_id")),
    ("embeddings", "steps", ("dataset", "episode_id", "step_id")),
)


@dataclass(frozen=True)
class Violation:
    table: str
    dataset: str
    rule: str
    count: int

    def message(self) -> str:
        return f"{self.table} of dataset {self.dataset!r}: {self.count} {self.rule}"


@dataclass(frozen=True)
class FileDamage:
    path: str
    dataset: str
    table: str
    problem: str

    def message(self) -> str:
        return f"{self.path}: {self.problem} ({self.table} of dataset {self.dataset!r})"


def file_damage(lake: Path, tables: dict, datasets: Optional[set[str]] = None) -> list[FileDamage]:
    """Listed files that are missing or whose size is not the recorded one."""
    out = []
    for table, entries in sorted(tables.items()):
        for entry in entries:
            if datasets is not None and entry.dataset not in datasets:
                continue
            file_path = Path(lake) / entry.path
            try:
                size = file_path.stat().st_size
            except FileNotFoundError:
                out.append(FileDamage(str(file_path), entry.dataset, table, "missing"))
                continue
            if size != entry.bytes:
                out.append(FileDamage(str(file_path), entry.dataset, table, f"{size} bytes, the manifest recorded {entry.bytes}"))
    return out


def key_violations(lake: Path, tables: dict, datasets: Iterable[str]) -> list[Violation]:
    """Key and reference violations among the files of `datasets`."""
    import duckdb

    datasets = set(datasets)
    con = duckdb.connect(":memory:")
    try:
        present = set()
        for table, cols in KEYS.items():
            files = [str(Path(lake) / e.path) for e in tables.get(table, []) if e.dataset in datasets and e.rows]
            if files:
                con.execute(
                    f"CREATE VIEW {table} AS SELECT {', '.join(cols)} FROM "
                    f"read_parquet({sql_string_list(files)}, hive_partitioning = false)"
                )
                present.add(table)
        out = []
        for table, cols in KEYS.items():
            if table in present:
                rows = con.execute(
                    f"SELECT dataset, count(*) FROM (SELECT {', '.join(cols)} FROM {table} GROUP BY ALL "
                    f"HAVING count(*) > 1) GROUP BY dataset ORDER BY dataset"
                ).fetchall()
                out += [Violation(table, ds, f"duplicate keys ({', '.join(cols)})", int(n)) for ds, n in rows]
        for child, parent, cols in REFERENCES:
            if child not in present:
                continue
            if parent in present:
                rows = con.execute(
                    f"SELECT dataset, count(*) FROM (SELECT DISTINCT {', '.join(cols)} FROM {child}) c "
                    f"ANTI JOIN {parent} p USING ({', '.join(cols)}) GROUP BY dataset ORDER BY dataset"
                ).fetchall()
            else:
                rows = con.execute(
                    f"SELECT dataset, count(*) FROM (SELECT DISTINCT {', '.join(cols)} FROM {child}) "
                    f"GROUP BY dataset ORDER BY dataset"
                ).fetchall()
            out += [Violation(child, ds, f"keys without their {parent} row", int(n)) for ds, n in rows]
        return out
    finally:
        con.close()


def touched_datasets(parent_tables: dict, draft_tables: dict) -> set[str]:
    """Datasets whose files in a key table differ between the parent and the draft."""
    out: set[str] = set()
    for table in KEYS:
        before = {(e.path, e.dataset) for e in parent_tables.get(table, [])}
        after = {(e.path, e.dataset) for e in draft_tables.get(table, [])}
        out |= {ds for _, ds in before ^ after}
    return out


def footer_damage(lake: Path, tables: dict) -> list[FileDamage]:
    """Files whose Parquet footer cannot be read or holds another row count than the manifest's."""
    import pyarrow.parquet as pq

    out = []
    for table, entries in sorted(tables.items()):
        for entry in entries:
            file_path = Path(lake) / entry.path
            if not file_path.is_file():
                continue
            try:
                rows = pq.ParquetFile(file_path).metadata.num_rows
            except Exception as exc:  # any reader error is the file's damage
                out.append(
                    FileDamage(str(file_path), entry.dataset, table, f"unreadable Parquet: {str(exc).splitlines()[0][:120]}")
                )
                continue
            if rows != entry.rows:
                out.append(FileDamage(str(file_path), entry.dataset, table, f"{rows} rows, the manifest recorded {entry.rows}"))
    return out


def ann_problems(lake: Path, tables: dict, artifacts, datasets: Iterable[str]) -> tuple[list[Violation], list[FileDamage]]:
    """Row counts (from the manifest, no file read) and file presence of the ANN segments of
    `datasets`, against the embeddings files each encoder's segments were built from."""
    violations, damage = [], []
    wanted = set(datasets)
    for encoder, ann in sorted(artifacts.ann.items()):  # catalog/artifacts.py Artifacts
        built = set(ann.built_from)
        listed = {e.path: e for e in tables.get("embeddings", [])}
        if not built <= set(listed):  # re-embedded since: stale until `rtcache index`, not broken
            continue
        for ds in sorted(wanted):
            expected = sum(listed[p].rows for p in built if listed[p].dataset == ds)
            segs = ann.segments(ds)
            got = sum(int(seg["rows"]) for seg in segs)
            if got != expected:
                violations.append(Violation("ann", ds, f"rows in the {encoder} ANN segments for {expected} embeddings", got))
            for seg in segs:
                for key in ("vectors", "ids", "index"):
                    if key in seg and not (lake / seg[key]).exists():
                        damage.append(FileDamage(seg[key], ds, "ann", "missing"))
    return violations, damage


def verify_lake(lake: Path, version) -> dict:
    """Every check on every dataset of a version: damage by file, then key violations."""
    damage = file_damage(lake, version.tables)
    damaged = {d.path for d in damage}
    damage += [d for d in footer_damage(lake, version.tables) if d.path not in damaged]
    intact = {ds for ds in {e.dataset for es in version.tables.values() for e in es} if not any(d.dataset == ds for d in damage)}
    violations = key_violations(lake, version.tables, intact)
    ann_violations, ann_damage = ann_problems(lake, version.tables, version.artifacts, intact)
    violations += ann_violations
    damage += ann_damage
    return {
        "version": version.id,
        "ok": not damage and not violations,
        "damaged_files": [{"path": d.path, "table": d.table, "dataset": d.dataset, "problem": d.problem} for d in damage],
        "violations": [{"table": v.table, "dataset": v.dataset, "rule": v.rule, "count": v.count} for v in violations],
        "datasets_checked": sorted(intact),
    }
