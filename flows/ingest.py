"""The ingest flow: plan (check every source) -> Beam pipeline into staging -> commit one version."""

from __future__ import annotations

import os
import time
from dataclasses import replace
from typing import Any, Optional, Sequence

from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from catalog.artifacts import DatasetRecord
from catalog.drafts import dataset_record, dummy_frames, replace_datasets
from catalog.versions import Version, commit_version, current_version
from lake.faults import kill_point
from lake.files import FileEntry, lake_dir, publish_staged, remove_staging
from schemas.errors import RTCacheError
from schemas.spec import load_spec_file
from transforms.plan import DatasetPlan, plan_ingest
from transforms.registry import resolve_specs


@task(name="plan-ingest", cache_policy=NO_CACHE)
def plan_task(sources: Sequence[str], spec_files: Sequence[str], splits: Optional[Sequence[str]] = None) -> list[DatasetPlan]:
    user_specs = [load_spec_file(f) for f in spec_files]
    return plan_ingest(sources, resolve_specs(user_specs), splits, given=[s.name for s in user_specs])


@task(name="run-ingest-pipeline", cache_policy=NO_CACHE)
def pipeline_task(
    plans: list[DatasetPlan], root: str, staging: str, pipeline_args: Sequence[str], progress: bool
) -> list[FileEntry]:
    tasks = [t for p in plans if p.filter_reason is None for t in p.tasks()]
    if not tasks:
        return []
    from transforms.ingest import run_ingest_pipeline  # Beam and TensorFlow: only when there is work

    specs = {p.name: p.spec for p in plans}
    return run_ingest_pipeline(tasks, specs, str(lake_dir(root)), staging, pipeline_args, progress=progress)


def _dataset_records(plans: list[DatasetPlan], files: list[FileEntry], lake) -> dict[str, DatasetRecord]:
    records = {}
    for plan in plans:
        mine = [f for f in files if f.dataset == plan.name]
        filtered = plan.source.expected_episodes if plan.filter_reason else 0
        rec = dataset_record(
            hz=plan.spec.hz,
            kind=plan.spec.action.kind,
            status="filtered" if plan.filter_reason else "ingested",
            reason=plan.filter_reason,
            source=plan.source.path,
            input_hash=plan.input_hash,
            spec_hash=plan.spec.config_hash(),
            episodes_in=plan.source.expected_episodes,
            files=mine,
            episodes_filtered=filtered,
            frames_dummy=dummy_frames(lake, mine),
        )
        rec = replace(rec, splits=tuple(plan.source.splits))
        accounted = rec.accounted_episodes()
        if accounted != rec.episodes_in:
            raise RTCacheError(
                f"{plan.source.path}: counts do not add up: dataset_info.json lists {rec.episodes_in} episodes, "
                f"ingest accounted for {accounted}"
            )
        records[plan.name] = rec
    return records


@task(name="commit-ingest", cache_policy=NO_CACHE)
def commit_task(
    root: str, plans: list[DatasetPlan], files: list[FileEntry], staging: str, repairing: bool = False
) -> tuple[Version, bool]:
    kill_point("ingest:staged")
    records = _dataset_records(plans, files, lake_dir(root))
    inputs = [p.input_record() for p in plans]

    def build(parent: Optional[Version]):
        # files enter lake/data only under the commit lock: `rtcache gc` (which holds it) never sees
        # a file that is published but not yet listed
        published = publish_staged(lake_dir(root), files, staging)
        kill_point("ingest:published")
        if repairing and _rewrites_in_place(parent, set(records), published):
            return None  # the damaged files are rewritten as they were: the version (and its embeddings) stands
        return replace_datasets(parent, "ingest", records, published, inputs)

    version, created = commit_version(root, build)
    remove_staging(lake_dir(root), staging)
    return version, created


def _same_inputs(plans: list[DatasetPlan], current: Optional[Version]) -> bool:
    return current is not None and all(
        p.name in current.datasets and current.datasets[p.name].input_hash == p.input_hash for p in plans
    )


def damaged_files(root: str, datasets: set[str], current: Optional[Version]) -> list:
    """Files of these datasets (tables and artifacts) the current version lists but the lake lacks or
    holds changed: size, then the full checksum (the cost of reading the dataset's lake files once,
    which an ingest of its source matches: it hashes every source shard)."""
    from catalog.invariants import content_damage

    if current is None:
        return []
    return content_damage(lake_dir(root), [e for e in current.all_files() if e.dataset in datasets])


SOURCE_TABLES = ("episodes", "steps", "frames", "quarantine", "duplicates")  # what an ingest writes from the source


def _has_embeddings(version: Optional[Version], dataset: str) -> bool:
    return version is not None and any(e.dataset == dataset for e in version.files("embeddings"))


def _rewrites_in_place(parent: Optional[Version], names: set[str], files: list[FileEntry]) -> bool:
    """The re-ingest wrote exactly the lake-table files the parent lists for these datasets, byte for
    byte (same paths, same checksums): the version is whole again with no new commit."""
    if parent is None:
        return False
    before = {(e.path, e.sha256) for t in SOURCE_TABLES for e in parent.files(t) if e.dataset in names}
    return bool(before) and all(e.sha256 for e in files) and before == {(e.path, e.sha256) for e in files}


def quarantine_reasons(root: str, version: Version, names: Sequence[str], top: int = 3) -> dict[str, dict[str, int]]:
    """The most frequent quarantine reasons of each named dataset that has any (reason -> episodes)."""
    import collections

    import pyarrow.parquet as pq

    out = {}
    for name in names:
        files = [e for e in version.files("quarantine") if e.dataset == name and e.rows]
        if files:
            reasons = collections.Counter(
                r for e in files for r in pq.read_table(lake_dir(root) / e.path, columns=["reason"]).column("reason").to_pylist()
            )
            out[name] = dict(reasons.most_common(top))
    return out


def ingest_report(
    root: str, version: Version, names: Sequence[str], created: bool, wall_s: float, parent: Optional[Version] = None
) -> dict[str, Any]:
    keys = (
        "status",
        "reason",
        "splits",
        "episodes_in",
        "episodes_ingested",
        "episodes_quarantined",
        "episodes_filtered",
        "episodes_duplicate",
        "steps",
        "frames",
        "frames_dummy",
    )
    return {
        "version": version.id,
        "parent": version.parent,
        "content_hash": version.content_hash,
        "created": created,
        "datasets": {n: {k: version.datasets[n].to_dict().get(k) for k in keys} for n in names},
        "quarantine_reasons": quarantine_reasons(root, version, names),
        # datasets of a parent written under another lake schema are not carried into this version
        "datasets_not_carried": sorted(set(parent.datasets) - set(version.datasets)) if parent and created else [],
        "wall_s": round(wall_s, 3),
    }


@flow(name="ingest")
def ingest_flow(
    sources: list[str],
    specs: Optional[list[str]] = None,
    root: str = ".rtcache",
    pipeline_args: Optional[list[str]] = None,
    progress: bool = False,
    splits: Optional[list[str]] = None,
    repair: bool = False,
) -> dict[str, Any]:
    """Ingest RLDS builder dirs into a new lake version under `root` (a no-op if nothing changed);
    every split of each source, or only `splits`. `repair` with no sources: the datasets of the
    current version whose files are damaged, from the sources their records name."""
    t0 = time.perf_counter()
    current = current_version(root)
    checked = None  # the damage already found, when --repair looked at every dataset
    if repair and not sources:
        if current is None:
            raise RTCacheError(f"{lake_dir(root)}: no lake version to repair")
        checked = damaged_files(root, set(current.datasets), current)
        sources = sorted({current.datasets[d.dataset].source for d in checked if d.dataset in current.datasets})
        if not sources:
            return {"version": current.id, "nothing_damaged": True, "repaired": [], "derived_dropped": []}
    plans = plan_task(sources, specs or [], splits)
    names = {p.name for p in plans}
    damage = [d for d in checked if d.dataset in names] if checked is not None else damaged_files(root, names, current)
    same = _same_inputs(plans, current)
    if same and not damage:
        return {**ingest_report(root, current, [p.name for p in plans], False, time.perf_counter() - t0), "repaired": []}
    staging = f"staging/{time.time_ns()}-{os.getpid()}"
    try:
        files = pipeline_task(plans, root, staging, pipeline_args or [], progress)
        in_place = same and all(d.table in SOURCE_TABLES for d in damage)  # derived damage: drop and rebuild
        version, created = commit_task(root, plans, files, staging, repairing=in_place)
    finally:
        remove_staging(lake_dir(root), staging)
    report = ingest_report(root, version, [p.name for p in plans], created, time.perf_counter() - t0, current)
    # a damaged dataset re-ingested from the same inputs: its lake files are rewritten (their names
    # derive from their content) and, byte for byte the same, the very version is whole again; a
    # damaged embeddings, index or ANN file cannot come from the source: that dataset's derived data
    # is dropped in a new version, which `rtcache embed` and `rtcache index` (or `rtcache build`) rebuild
    from catalog.invariants import content_damage

    damaged_paths = {d.path for d in damage}  # only the damaged files are read again: the rest was just checked
    still = {
        d.path
        for d in content_damage(lake_dir(root), [e for e in version.all_files() if str(lake_dir(root) / e.path) in damaged_paths])
    }
    report["repaired"] = sorted(d.path for d in damage if d.table in SOURCE_TABLES and d.path not in still)
    report["derived_dropped"] = (
        sorted(ds for ds in names if _has_embeddings(current, ds) and not _has_embeddings(version, ds)) if created else []
    )
    return report
