"""What every lake version guarantees, checked before a commit makes it current and by `rtcache
verify --lake` on an existing one:

- files: every file the version lists (its tables' and its artifacts': ANN segments, sample
  sidecars) exists, with the size and the SHA-256 the manifest recorded (lake/checksums.py);
- keys: `(dataset, episode_id)` unique in episodes, `(dataset, episode_id, step_id)` in steps,
  `(dataset, episode_id, step_id, camera)` in frames and, per encoder, in embeddings;
- references: every step has its episode, every frame and every embedding its step; each source
  frame is stored once ((dataset, episode_id, camera, source_step) unique), under the first step
  that shows it, and every step's `frame_step` names a stored frame;
- ANN segments (artifact "ann", lake/ann.py): per encoder and dataset, the segments hold as
  many rows as the embeddings files they were built from, and every segment file exists.

A commit checks the keys of the datasets it touched only (an append's cost stays independent of
the memory's size); `verify --lake` checks them all. DuckDB reads only the key columns."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional

from catalog.sql import sql_string_list
from lake.ann import FILE_KEYS as ANN_FILE_KEYS
from lake.vectors import read_runs
from schemas.lake import LAKE_TABLES

TABLE_FILES = set(LAKE_TABLES)  # Parquet files whose footer row count the manifest records

KEYS = {
    "episodes": ("dataset", "episode_id"),
    "steps": ("dataset", "episode_id", "step_id"),
    "frames": ("dataset", "episode_id", "step_id", "camera"),
    "embeddings": ("encoder", "dataset", "episode_id", "step_id", "camera"),
}
# Each source frame is stored once: a second key of frames (schemas/lake.py FRAMES)
SOURCE_KEYS = {"frames": ("dataset", "episode_id", "camera", "source_step")}
VIEW_COLUMNS = {"frames": (*KEYS["frames"], "source_step"), "steps": (*KEYS["steps"], "frame_step")}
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


def file_damage(lake: Path, entries: Iterable, datasets: Optional[set[str]] = None) -> list[FileDamage]:
    """Listed files (FileEntry rows: tables' and artifacts') missing or of another size than recorded."""
    out = []
    for entry in entries:
        if datasets is not None and entry.dataset not in datasets:
            continue
        file_path = Path(lake) / entry.path
        try:
            size = file_path.stat().st_size
        except FileNotFoundError:
            out.append(FileDamage(str(file_path), entry.dataset, entry.table, "missing"))
            continue
        if size != entry.bytes:
            out.append(
                FileDamage(str(file_path), entry.dataset, entry.table, f"{size} bytes, the manifest recorded {entry.bytes}")
            )
    return out


def content_damage(lake: Path, entries: Iterable) -> list[FileDamage]:
    """Missing or resized files, then the checksums of the others recomputed: what a re-ingest
    checks of the datasets it names."""
    entries = list(entries)
    damage = file_damage(lake, entries)
    bad = {d.path for d in damage}
    return damage + checksum_damage(lake, [e for e in entries if str(Path(lake) / e.path) not in bad])


def checksum_damage(lake: Path, entries: Iterable) -> list[FileDamage]:
    """Files whose content no longer has the checksum the manifest recorded (read in full; entries
    without a recorded checksum, from manifests older than checksums, are skipped)."""
    from lake.checksums import file_sha256

    out = []
    for entry in entries:
        file_path = Path(lake) / entry.path
        if not entry.sha256 or not file_path.is_file():
            continue
        got = file_sha256(file_path)
        if got != entry.sha256:
            out.append(
                FileDamage(
                    str(file_path),
                    entry.dataset,
                    entry.table,
                    f"content changed: sha256 {got[:12]}…, the manifest recorded {entry.sha256[:12]}…",
                )
            )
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
                    f"CREATE VIEW {table} AS SELECT {', '.join(VIEW_COLUMNS.get(table, cols))} FROM "
                    f"read_parquet({sql_string_list(files)}, hive_partitioning = false)"
                )
                present.add(table)
        out = []
        for table, cols in [*KEYS.items(), *SOURCE_KEYS.items()]:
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
        if {"steps", "frames"} <= present:
            out += _frame_step_violations(con)
        return out
    finally:
        con.close()


def _frame_step_violations(con) -> list[Violation]:
    """Steps whose `frame_step` names no stored frame (in a dataset that stores frames), and frames
    stored under a step that does not show them first (its frame_step is another step)."""
    missing = con.execute(
        "SELECT dataset, count(*) FROM steps s WHERE dataset IN (SELECT DISTINCT dataset FROM frames) AND NOT EXISTS "
        "(SELECT 1 FROM frames f WHERE f.dataset = s.dataset AND f.episode_id = s.episode_id AND f.step_id = s.frame_step) "
        "GROUP BY dataset ORDER BY dataset"
    ).fetchall()
    misplaced = con.execute(
        "SELECT dataset, count(*) FROM (SELECT DISTINCT dataset, episode_id, step_id FROM frames) f "
        "JOIN steps s USING (dataset, episode_id, step_id) WHERE s.frame_step IS DISTINCT FROM s.step_id "
        "GROUP BY dataset ORDER BY dataset"
    ).fetchall()
    return [Violation("steps", ds, "steps whose frame_step names no stored frame", int(n)) for ds, n in missing] + [
        Violation("frames", ds, "frames stored under a step that is not their first (steps.frame_step)", int(n))
        for ds, n in misplaced
    ]


def touched_datasets(parent_tables: dict, draft_tables: dict) -> set[str]:
    """Datasets whose files in a key table differ between the parent and the draft."""
    out: set[str] = set()
    for table in KEYS:
        before = {(e.path, e.dataset) for e in parent_tables.get(table, [])}
        after = {(e.path, e.dataset) for e in draft_tables.get(table, [])}
        out |= {ds for _, ds in before ^ after}
    return out


def footer_damage(lake: Path, entries: Iterable) -> list[FileDamage]:
    """Parquet files whose footer cannot be read or holds another row count than the manifest's."""
    import pyarrow.parquet as pq

    out = []
    for entry in entries:
        file_path = Path(lake) / entry.path
        if not file_path.is_file() or not entry.path.endswith(".parquet") or entry.table not in TABLE_FILES:
            continue
        try:
            rows = pq.ParquetFile(file_path).metadata.num_rows
        except Exception as exc:  # any reader error is the file's damage
            out.append(
                FileDamage(str(file_path), entry.dataset, entry.table, f"unreadable Parquet: {str(exc).splitlines()[0][:120]}")
            )
            continue
        if rows != entry.rows:
            out.append(FileDamage(str(file_path), entry.dataset, entry.table, f"{rows} rows, the manifest recorded {entry.rows}"))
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
                for key in ANN_FILE_KEYS:
                    if key in seg and not (lake / seg[key]).exists():
                        damage.append(FileDamage(seg[key], ds, "ann", "missing"))
            outside = sum(_runs_outside(lake, seg, listed) for seg in segs if "runs" in seg and (lake / seg["runs"]).exists())
            if outside:
                violations.append(
                    Violation("ann", ds, f"{encoder} ANN runs naming bytes outside the version's embeddings", outside)
                )
    return violations, damage


def _runs_outside(lake: Path, seg: dict, listed: dict) -> int:
    """How many of a segment's runs (lake/vectors.py) name a file that is not one of the version's
    embeddings files, or bytes past its recorded size, or a run whose rows do not add up to the segment's."""
    try:
        runs, dim = read_runs(lake / seg["runs"])
    except (ValueError, KeyError, TypeError):
        return 1
    bad = sum(1 for r in runs if r.path not in listed or r.offset < 0 or r.offset + r.rows * dim * 2 > listed[r.path].bytes)
    return bad + int(sum(r.rows for r in runs) != int(seg["rows"]))


def verify_lake(lake: Path, version, quick: bool = False) -> dict:
    """Every check on every dataset of a version: damage by file (size, Parquet footer and, unless
    `quick`, every recorded checksum recomputed), then key violations of the intact datasets."""
    import time

    entries = version.all_files()
    damage = file_damage(lake, entries)
    damaged = {d.path for d in damage}
    damage += [d for d in footer_damage(lake, entries) if d.path not in damaged]
    hashed = [e for e in entries if e.sha256 and str(Path(lake) / e.path) not in {d.path for d in damage}]
    t0 = time.perf_counter()
    if not quick:
        damage += checksum_damage(lake, hashed)
    hash_s = time.perf_counter() - t0
    intact = {ds for ds in {e.dataset for e in entries} if not any(d.dataset == ds for d in damage)}
    violations = key_violations(lake, version.tables, intact)
    ann_violations, ann_damage = ann_problems(lake, version.tables, version.artifacts, intact)
    violations += ann_violations
    damage += [d for d in ann_damage if str(Path(lake) / d.path) not in {x.path for x in damage}]
    hashed_bytes = 0 if quick else sum(e.bytes for e in hashed)
    return {
        "version": version.id,
        "ok": not damage and not violations,
        "damaged_files": [{"path": d.path, "table": d.table, "dataset": d.dataset, "problem": d.problem} for d in damage],
        "violations": [{"table": v.table, "dataset": v.dataset, "rule": v.rule, "count": v.count} for v in violations],
        "datasets_checked": sorted(intact),
        "files": len(entries),
        "checksums": "sizes only (--quick)" if quick else "verified",
        "files_hashed": 0 if quick else len(hashed),
        "files_without_checksum": sum(1 for e in entries if not e.sha256),
        "bytes_hashed": hashed_bytes,
        "hash_mb_per_s": round(hashed_bytes / 1e6 / hash_s, 1) if hashed_bytes and hash_s > 0 else None,
    }
