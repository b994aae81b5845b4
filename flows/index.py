"""The index flow: centroids, sampled local indexes and the full-memory ANN segments from one
encoder's embeddings of a version."""

from __future__ import annotations

import os
import time
from dataclasses import asdict, replace
from typing import Any, Optional

import pyarrow.parquet as pq
from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from catalog.artifacts import AnnArtifact, IndexArtifact
from catalog.drafts import add_files
from catalog.versions import Version, commit_version, get_version
from lake.ann import ANN_TABLES, AnnParams, segments_from_entries
from lake.files import FileEntry, lake_dir, publish_staged, remove_staging
from schemas.defaults import DEFAULT_ENCODER
from schemas.errors import RTCacheError
from transforms.sampling import write_mmap_sidecars
from transforms.tasks import EmbeddingsTask, IndexParams


def _embeddings_outputs(version: Version, encoder: str) -> list[str]:
    art = version.artifacts.embeddings.get(encoder)
    if art is None:
        have = ", ".join(version.artifacts.embeddings) or "none"
        raise RTCacheError(
            f"version {version.id} has no embeddings for encoder {encoder!r} (have: {have}); run `rtcache embed` first"
        )
    return list(art.outputs)


@task(name="plan-index", cache_policy=NO_CACHE)
def plan_index_task(root: str, params: IndexParams, version: Optional[str]) -> tuple[Version, list[EmbeddingsTask]]:
    if params.sample_size < 1:
        raise RTCacheError("--sample-size must be at least 1")
    if params.sampling not in ("random", "cluster"):
        raise RTCacheError(f"unknown sampling {params.sampling!r} (random or cluster)")
    found = get_version(root, version)
    outputs = set(_embeddings_outputs(found, params.encoder))
    lake = lake_dir(root)
    return found, [EmbeddingsTask(e.dataset, str(lake / e.path)) for e in found.files("embeddings") if e.path in outputs]


def index_up_to_date(version: Version, params: IndexParams) -> bool:
    """Input key of the index: same parameters and built from exactly the current embeddings (appends
    fold their frames in and extend `built_from`), so rebuilding would reproduce it."""
    idx = version.artifacts.index.get(params.encoder)
    if idx is None or params.encoder not in version.artifacts.ann:  # no ANN: built before the segments existed
        return False
    same = idx.same_params(params.sample_size, params.sampling, params.seed, params.clusters)
    ann = version.artifacts.ann[params.encoder]
    same = same and AnnParams.from_record(ann.params) == AnnParams(kind=params.ann_kind)
    # segments written before confidence calibration existed have no `.calib.npy`: rebuild them
    same = same and all("calibration" in seg for ds in ann.datasets for seg in ann.segments(ds))
    return same and sorted(idx.built_from) == sorted(_embeddings_outputs(version, params.encoder))


@task(name="run-index-pipeline", cache_policy=NO_CACHE)
def index_pipeline_task(
    tasks: list[EmbeddingsTask], params: IndexParams, root: str, staging: str, pipeline_args: list[str]
) -> list[FileEntry]:
    if not tasks:
        return []
    from transforms.index import run_index_pipeline  # Beam: only when there is work

    return run_index_pipeline(tasks, params, str(lake_dir(root)), staging, pipeline_args)


def index_stats(lake, files: list[FileEntry], sidecars: dict[str, Any], params: IndexParams) -> dict[str, Any]:
    """Per dataset and camera: frames, sampled rows, the fraction sampled, and a note when S > frames."""
    totals: dict[tuple[str, Optional[str]], int] = {}
    for entry in files:
        if entry.table == "centroids":
            table_rows = pq.read_table(lake / entry.path, columns=["dataset", "camera", "count"]).to_pylist()
            for row in table_rows:
                totals[(row["dataset"], row["camera"])] = int(row["count"])
    out: dict[str, Any] = {}
    for ds, cams in sidecars.items():
        for cam, info in cams.items():
            if cam == "_dataset":
                continue
            total = totals.get((ds, cam), info["rows"])
            rec = {**info, "frames": total, "fraction": round(info["rows"] / total, 6) if total else 0.0}
            if params.sample_size >= total:
                rec["note"] = f"sample size {params.sample_size} >= the {total} frames of {ds}/{cam}: whole dataset taken"
            out.setdefault(ds, {})[cam] = rec
        ds_total = totals.get((ds, None), sum(c["frames"] for c in out[ds].values()))
        rows = sum(c["rows"] for c in out[ds].values())
        out[ds]["_dataset"] = {
            "frames": ds_total,
            "rows": rows,
            "fraction": round(rows / ds_total, 6) if ds_total else 0.0,
            **cams.get("_dataset", {}),
        }
    return out


@task(name="commit-index", cache_policy=NO_CACHE)
def commit_index_task(
    root: str, params: IndexParams, built_from: Version, files: list[FileEntry], staging: str
) -> tuple[Version, bool, dict]:
    lake = lake_dir(root)
    source_outputs = sorted(_embeddings_outputs(built_from, params.encoder))
    stats: dict[str, Any] = {}

    def build(parent: Optional[Version]):
        if parent is None or sorted(_embeddings_outputs(parent, params.encoder)) != source_outputs:
            raise RTCacheError(f"the embeddings of {params.encoder!r} changed since {built_from.id}; run `rtcache index` again")
        published = publish_staged(lake, files, staging)  # under the commit lock (see gc)
        ann_files = [e for e in published if e.table in ANN_TABLES]  # hashed as they were written
        segments = segments_from_entries(ann_files)
        published = [e for e in published if e.table not in ANN_TABLES]
        sidecars = write_mmap_sidecars(lake, published, params)
        stats.update(index_stats(lake, published, sidecars, params))
        previous = parent.artifacts.index.get(params.encoder)
        old = set(previous.outputs) if previous else set()
        index = IndexArtifact(
            params.sample_size,
            params.sampling,
            params.seed,
            params.clusters,
            tuple(source_outputs),
            tuple(sorted(e.path for e in published)),
            dict(stats),
        )
        ann = AnnArtifact.from_dict(
            {"params": asdict(AnnParams(kind=params.ann_kind)), "built_from": source_outputs, "datasets": segments}
        )
        artifacts = parent.artifacts.with_index(params.encoder, index).with_ann(params.encoder, ann)
        draft = add_files(parent, "index", published, artifacts, drop=lambda e: e.path in old)
        return replace(draft, artifact_files=ann_files)

    version, created = commit_version(root, build)
    remove_staging(lake, staging)
    return version, created, stats


@flow(name="index")
def index_flow(
    root: str = ".rtcache",
    encoder: str = DEFAULT_ENCODER,
    sample_size: int = 5000,
    sampling: str = "random",
    seed: int = 0,
    clusters: int = 16,
    version: Optional[str] = None,
    pipeline_args: Optional[list[str]] = None,
    ann_kind: str = "ivf-rabitq",
) -> dict[str, Any]:
    """Build per-dataset centroids and seeded local-index samples; commit a new version."""
    t0 = time.perf_counter()
    try:
        AnnParams(kind=ann_kind)
    except ValueError as exc:
        raise RTCacheError(str(exc)) from None
    params = IndexParams(encoder, sample_size, sampling, seed, clusters, ann_kind)
    built_from, tasks = plan_index_task(root, params, version)
    if version is None and index_up_to_date(built_from, params):
        idx = built_from.artifacts.index[encoder]
        return {
            "version": built_from.id,
            "parent": built_from.parent,
            "content_hash": built_from.content_hash,
            "created": False,
            "encoder": encoder,
            "sample_size": sample_size,
            "sampling": sampling,
            "seed": seed,
            "built_from": built_from.id,
            "datasets": idx.datasets,
            "notes": ["index already up to date with these embeddings and parameters"],
            "wall_s": round(time.perf_counter() - t0, 3),
        }
    staging = f"staging/{time.time_ns()}-{os.getpid()}"
    try:
        files = index_pipeline_task(tasks, params, root, staging, pipeline_args or [])
        version, created, stats = commit_index_task(root, params, built_from, files, staging)
    finally:
        remove_staging(lake_dir(root), staging)
    notes = [c["note"] for ds in stats.values() for c in ds.values() if c.get("note")]
    return {
        "version": version.id,
        "parent": version.parent,
        "content_hash": version.content_hash,
        "created": created,
        "encoder": encoder,
        "sample_size": sample_size,
        "sampling": sampling,
        "seed": seed,
        "built_from": built_from.id,
        "datasets": stats,
        "notes": notes,
        "wall_s": round(time.perf_counter() - t0, 3),
    }
