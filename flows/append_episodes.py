"""The append flow: a lab's new episodes into the memory without rebuilding anything.

    plan (validate the source and its spec) -> unify into staging (the ingest pipeline itself, told
    the dataset's episodes in the lake: a copy of one becomes a duplicates row) -> embed only the
    new frames (RunInference)
    -> commit one version (under the commit lock: re-check presence, fold centroids by running
       mean and local indexes by seeded bottom-k, so each stays a uniform sample) -> upsert into the
       published Qdrant / MongoDB targets (retried; `rtcache publish` catches a failed one up).

Nothing here reads the rest of the memory: the cost is O(new frames + the dataset's episode keys +
its local-index sample size), whatever the memory's size."""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass, replace
from typing import Any, Optional

import pyarrow as pa
import pyarrow.parquet as pq
from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from pydantic import SecretStr

from catalog.artifacts import Artifacts, DatasetRecord, IndexArtifact
from catalog.drafts import dataset_record, dummy_frames, extend_dataset
from catalog.settings import model_dir_for
from catalog.versions import Version, VersionDraft, commit_version, current_version, get_version
from flows.index import index_stats
from lake.ann import AnnParams, staged_entries, write_dataset_segments
from lake.faults import kill_point
from lake.files import FileEntry, lake_dir, publish_staged, remove_staging, write_partition_file
from schemas.errors import RTCacheError, SourceError
from schemas.spec import load_spec_file
from transforms.encoders import EncoderInfo, resolve_encoder
from transforms.fold import drop_episodes, fold_centroids, fold_local_index
from transforms.plan import DatasetPlan, plan_ingest
from transforms.registry import resolve_specs
from transforms.sampling import write_mmap_sidecars
from transforms.tasks import FramesTask, IndexParams

EPISODE_TABLES = ("episodes", "steps", "frames", "embeddings")


# --- pure-ish helpers (lake reads of one dataset only) -------------------------------------------


def existing_episodes(root: str, version: Optional[Version], dataset: str) -> dict[str, str]:
    """Episode id -> content hash (record sha1) of one dataset in a version: only its episodes files
    are read."""
    if version is None:
        return {}
    out: dict[str, str] = {}
    for entry in version.files("episodes"):
        if entry.dataset == dataset:
            table = pq.read_table(lake_dir(root) / entry.path, columns=["episode_id", "record_sha1"])
            out.update(zip(table.column("episode_id").to_pylist(), table.column("record_sha1").to_pylist()))
    return out


def staged_episodes(root: str, files: list[FileEntry]) -> pa.Table:
    """The staged episodes rows (id, content hash, where they were read)."""
    cols = ["dataset", "episode_id", "record_sha1", "source", "split", "source_shard", "record_index"]
    tables = [pq.read_table(lake_dir(root) / e.path, columns=cols) for e in files if e.table == "episodes"]
    return pa.concat_tables(tables) if tables else pa.table({c: [] for c in cols})


def without_episodes(root: str, files: list[FileEntry], drop: set[str], staging: str) -> list[FileEntry]:
    """Staged files with the rows of `drop` episodes removed (rewritten under a new name, or gone)."""
    if not drop:
        return files
    lake = lake_dir(root)
    out = []
    for entry in files:
        if entry.table not in EPISODE_TABLES:
            out.append(entry)
            continue
        table = pq.read_table(lake / entry.path)
        kept = drop_episodes(table, drop)
        if kept.num_rows == table.num_rows:
            out.append(entry)
        elif kept.num_rows:
            key = entry.path + "|without|" + hashlib.sha1("|".join(sorted(drop)).encode()).hexdigest()
            out.append(write_partition_file(lake, staging, entry.table, entry.dataset, kept.to_pydict(), key))
    return out


def already_appended(version: Optional[Version], plan: DatasetPlan) -> bool:
    """Whether this exact source (by input hash) was already ingested or appended into its dataset."""
    rec = version.datasets.get(plan.name) if version else None
    return rec is not None and plan.input_hash in (*(rec.appended_inputs or ()), rec.input_hash)


def _final_path(entry: FileEntry, staging: str) -> str:
    return entry.path[len(staging) + 1 :] if entry.path.startswith(staging + "/") else entry.path


def _rows(files: list[FileEntry], table: str) -> int:
    return sum(e.rows for e in files if e.table == table)


def _read_tables(root: str, paths: list[str]) -> Optional[pa.Table]:
    tables = [pq.read_table(lake_dir(root) / p) for p in paths]
    return pa.concat_tables(tables) if tables else None


APPENDED_COUNTS = (
    "episodes_in",
    "episodes_ingested",
    "episodes_quarantined",
    "episodes_duplicate",
    "steps",
    "frames",
    "frames_dummy",
)


def appended_record(parent: Optional[Version], plan: DatasetPlan, new: list[FileEntry], frames_dummy: int) -> DatasetRecord:
    """The dataset's manifest line after the append: counts grow by what this source added (its
    copies of episodes already present are duplicates), so episodes_in = ingested + quarantined +
    filtered + duplicate still holds; the input hash chains the sources."""
    fresh = dataset_record(
        hz=plan.spec.hz,
        kind=plan.spec.action.kind,
        status="ingested",
        reason=None,
        source=plan.source.path,
        input_hash=plan.input_hash,
        spec_hash=plan.spec.config_hash(),
        episodes_in=plan.source.expected_episodes,
        files=new,
        frames_dummy=frames_dummy,
    )
    if fresh.accounted_episodes() != fresh.episodes_in:
        raise RTCacheError(
            f"{plan.source.path}: counts do not add up: dataset_info.json lists {fresh.episodes_in} "
            f"episodes, the append accounted for {fresh.accounted_episodes()}"
        )
    prev = parent.datasets.get(plan.name) if parent else None
    if prev is None:
        return replace(fresh, appended_inputs=(plan.input_hash,))
    grown = {k: int(getattr(prev, k)) + int(getattr(fresh, k)) for k in APPENDED_COUNTS}
    return replace(
        prev,
        **grown,
        input_hash=hashlib.sha256(f"{prev.input_hash}|{plan.input_hash}".encode()).hexdigest(),
        appended_inputs=(*(prev.appended_inputs or ()), plan.input_hash),
    )


def fold_index(
    root: str, parent: Version, encoder: str, dataset: str, new_embeddings: list[str], staging: str
) -> Optional[tuple[list[FileEntry], set[str], IndexArtifact]]:
    """Fold new embeddings into one encoder's centroids and local index of one dataset.
    Returns (staged files, the dataset's old index files, the index artifact) or None (no index)."""
    idx = parent.artifacts.index.get(encoder)
    if idx is None:
        return None
    outputs = set(idx.outputs)
    old_c = [e.path for e in parent.files("centroids") if e.dataset == dataset and e.path in outputs]
    old_l = [e.path for e in parent.files("local_index") if e.dataset == dataset and e.path in outputs]
    new = _read_tables(root, new_embeddings)
    if new is None:
        return None
    from schemas.lake import CENTROIDS, LOCAL_INDEX

    cent = fold_centroids(_read_tables(root, old_c) or CENTROIDS.empty_table(), new, dataset, encoder)
    sample = fold_local_index(
        _read_tables(root, old_l) or LOCAL_INDEX.empty_table(), new, dataset, encoder, idx.sample_size, idx.seed
    )
    lake = lake_dir(root)
    key = "|".join(sorted(old_c + old_l + new_embeddings))
    files = [
        write_partition_file(lake, staging, "centroids", dataset, cent.to_pydict(), "fold|" + key),
        write_partition_file(lake, staging, "local_index", dataset, sample.to_pydict(), "fold|" + key),
    ]
    return files, set(old_c + old_l), idx


@dataclass
class Folded:
    """What folding an append's new rows into every encoder's artifacts gives the commit."""

    artifacts: Artifacts
    files: list[FileEntry]  # published centroids and local-index files (ANN segments are listed in artifacts)
    replaced: set[str]  # the index files they replace


def fold_encoder(
    root: str,
    parent: Version,
    artifacts: Artifacts,
    info: EncoderInfo,
    dataset: str,
    new_emb: list[str],
    frames_final: list[str],
    staging: str,
) -> tuple[Artifacts, list[FileEntry], set[str]]:
    """One encoder: embeddings artifact extended, index folded (by running mean and seeded bottom-k),
    and a segment of the new rows added to the ANN (its cost independent of the memory's size)."""
    lake = lake_dir(root)
    emb = artifacts.embeddings[info.name]
    artifacts = artifacts.with_embeddings(
        info.name,
        replace(
            emb, files={**emb.files, **{p: dataset for p in frames_final}}, outputs=tuple(sorted(set(emb.outputs) | set(new_emb)))
        ),
    )
    folded = fold_index(root, parent, info.name, dataset, new_emb, staging)
    if folded is None:
        return artifacts, [], set()
    fold_files, old_files, idx = folded
    fold_pub = publish_staged(lake, fold_files, staging)
    params = IndexParams(info.name, idx.sample_size, idx.sampling, idx.seed, idx.clusters)
    stats = index_stats(lake, fold_pub, write_mmap_sidecars(lake, fold_pub, params), params)[dataset]
    artifacts = artifacts.with_index(
        info.name,
        replace(
            idx,
            outputs=tuple(sorted((set(idx.outputs) - old_files) | {e.path for e in fold_pub})),
            built_from=tuple(sorted(set(idx.built_from) | set(new_emb))),
            datasets={**idx.datasets, dataset: stats},
            folded_appends=idx.folded_appends + 1,
        ),
    )
    ann = artifacts.ann.get(info.name)
    if ann is not None and new_emb:
        sums: dict = {}
        segs = write_dataset_segments(
            lake, info.name, dataset, new_emb, "append", AnnParams.from_record(ann.params), staging, sums
        )
        publish_staged(lake, staged_entries(staging, dataset, segs, sums), staging)  # hashed again at the commit: small
        artifacts = artifacts.with_ann(info.name, ann.with_segments(dataset, segs, new_emb))
    return artifacts, fold_pub, old_files


def fold_all(
    root: str,
    parent: Version,
    infos: list[EncoderInfo],
    dataset: str,
    by_stage: dict[str, list[FileEntry]],
    ingest_key: str,
    frames_final: list[str],
) -> Folded:
    staging = f"staging/fold-{time.time_ns()}-{os.getpid()}"
    out = Folded(parent.artifacts, [], set())
    try:
        for info in infos:
            new_emb = [e.path for e in by_stage.get(embed_staging_dir(ingest_key, info), []) if e.table == "embeddings"]
            out.artifacts, files, replaced = fold_encoder(
                root, parent, out.artifacts, info, dataset, new_emb, frames_final, staging
            )
            out.files += files
            out.replaced |= replaced
    finally:
        remove_staging(lake_dir(root), staging)
    return out


# --- tasks ----------------------------------------------------------------------------------------


@task(name="plan-append", cache_policy=NO_CACHE)
def plan_append_task(source: str, spec_files: list[str], splits: Optional[list[str]] = None) -> DatasetPlan:
    user_specs = [load_spec_file(f) for f in spec_files]
    (plan,) = plan_ingest([source], resolve_specs(user_specs), splits, given=[s.name for s in user_specs])
    if plan.filter_reason:
        raise SourceError(plan.source.path, f"dataset {plan.name!r} is filtered out of the memory ({plan.filter_reason})")
    return plan


@task(name="resolve-encoders", cache_policy=NO_CACHE)
def resolve_encoders_task(root: str, model_dir: Optional[str]) -> list[EncoderInfo]:
    """Every encoder the memory holds embeddings of, with the same weights (else refuse: a memory
    never mixes weights under one encoder name)."""
    parent = current_version(root)
    infos = []
    for name, art in sorted((parent.artifacts.embeddings if parent else {}).items()):
        info = resolve_encoder(name, model_dir)
        if info.weights_hash != art.weights_hash or info.dim != art.dim:
            raise RTCacheError(
                f"encoder {name!r} at {model_dir or 'the default model location'} has weights {info.weights_hash[:12]} "
                f"({info.dim}-d) but the memory's embeddings were made with {art.weights_hash[:12]} ({art.dim}-d); "
                f"pass the same --model-dir, or re-embed with `rtcache embed`"
            )
        infos.append(info)
    return infos


@task(name="unify-new-episodes", cache_policy=NO_CACHE)
def unify_task(plan: DatasetPlan, root: str, staging: str, pipeline_args: list[str]) -> list[FileEntry]:
    """Unify the source exactly as ingest does, against the dataset's episodes in the lake: a record
    whose content is already there becomes a duplicates row, and the ids in use are taken."""
    from transforms.ingest import run_ingest_pipeline  # Beam and TensorFlow: only when there is work

    existing = {plan.name: existing_episodes(root, current_version(root), plan.name)}
    return run_ingest_pipeline(
        plan.tasks(), {plan.name: plan.spec}, str(lake_dir(root)), staging, pipeline_args, existing=existing
    )


@task(name="embed-new-frames", cache_policy=NO_CACHE)
def embed_new_task(
    root: str,
    files: list[FileEntry],
    ingest_staging: str,
    info: EncoderInfo,
    staging: str,
    device: str,
    batch_size: int,
    pipeline_args: list[str],
) -> list[FileEntry]:
    lake = lake_dir(root)
    tasks = [FramesTask(e.dataset, str(lake / e.path), _final_path(e, ingest_staging)) for e in files if e.table == "frames"]
    if not tasks:
        return []
    from transforms.embed import run_embed_pipeline  # Beam and torch: only when there is work

    return run_embed_pipeline(tasks, info, str(lake), staging, device, batch_size, pipeline_args)


def raced_episodes(root: str, parent: Optional[Version], dataset: str, staged: list[FileEntry]) -> pa.Table:
    """Staged episodes that a concurrent append landed first (same content: they become duplicates).
    The same id with other content is refused: a rerun gives the newcomer a hashed id."""
    existing = existing_episodes(root, parent, dataset)
    rows = staged_episodes(root, staged)
    ids, shas = rows.column("episode_id").to_pylist(), rows.column("record_sha1").to_pylist()
    clash = [i for i, (ep, sha) in enumerate(zip(ids, shas)) if ep in existing and existing[ep] != sha]
    if clash:
        raise RTCacheError(
            f"dataset {dataset!r}: a concurrent append landed another episode with id {ids[clash[0]]!r}; "
            f"run the append again (it then gives this one a content-hashed id)"
        )
    return rows.take(pa.array([i for i, ep in enumerate(ids) if ep in existing], pa.int64()))


def raced_duplicates(root: str, raced: pa.Table, input_hash: str, staging: str) -> list[FileEntry]:
    """duplicates rows for episodes a concurrent append landed first."""
    if raced.num_rows == 0:
        return []
    rows_by_column = raced.to_pydict()
    rows = {
        "dataset": rows_by_column["dataset"],
        "source": rows_by_column["source"],
        "split": rows_by_column["split"],
        "reference": [f"{s}#{i}" for s, i in zip(rows_by_column["source_shard"], rows_by_column["record_index"])],
        "duplicate_of": rows_by_column["episode_id"],
    }
    return [
        write_partition_file(lake_dir(root), staging, "duplicates", rows_by_column["dataset"][0], rows, f"{input_hash}|raced")
    ]


@dataclass
class Landing:
    """The staged files that are still new under the commit lock, and what the report says of them."""

    kept: dict[str, list[FileEntry]]  # staging dir -> files
    ingest_key: str
    report: dict[str, Any]


def land(root: str, parent: Optional[Version], plan: DatasetPlan, staged: dict[str, list[FileEntry]]) -> Landing:
    """Re-check under the lock: episodes a concurrent append landed first become duplicates."""
    ingest_key = next(iter(staged))
    raced = raced_episodes(root, parent, plan.name, staged[ingest_key])
    race_ids = set(raced.column("episode_id").to_pylist())
    kept = {k: without_episodes(root, v, race_ids, k) for k, v in staged.items()}
    kept[ingest_key] = kept[ingest_key] + raced_duplicates(root, raced, plan.input_hash, ingest_key)
    new = kept[ingest_key]
    report = {
        "already_present": _rows(new, "duplicates"),
        "new_episodes": _rows(new, "episodes"),
        "quarantined": _rows(new, "quarantine"),
    }
    return Landing(kept, ingest_key, report)


@task(name="commit-append", cache_policy=NO_CACHE)
def commit_append_task(
    root: str, plan: DatasetPlan, staged: dict[str, list[FileEntry]], infos: list[EncoderInfo]
) -> tuple[Version, bool, dict[str, Any]]:
    lake = lake_dir(root)
    report: dict[str, Any] = {}
    kill_point("append:staged")

    def build(parent: Optional[Version]) -> Optional[VersionDraft]:
        prev = parent.datasets.get(plan.name) if parent else None
        if prev is not None and prev.status == "filtered":
            raise RTCacheError(f"{plan.source.path}: dataset {plan.name!r} is filtered in the current version")
        if already_appended(parent, plan):
            report.update(
                already_present=plan.source.expected_episodes, new_episodes=0, reason="this source was already appended"
            )
            return None
        landing = land(root, parent, plan, staged)
        report.update(landing.report)
        if not landing.report["new_episodes"] and not landing.report["quarantined"]:
            return None
        frames_dummy = dummy_frames(lake, landing.kept[landing.ingest_key])
        by_stage = {k: publish_staged(lake, v, k) for k, v in landing.kept.items()}
        published = [f for v in by_stage.values() for f in v]
        frames_final = [e.path for e in published if e.table == "frames"]
        folded = (
            fold_all(root, parent, infos, plan.name, by_stage, landing.ingest_key, frames_final)
            if parent
            else Folded(Artifacts(), [], set())
        )
        report["new_files"] = {
            "steps": [e.path for e in published if e.table == "steps"],
            "embeddings": [e.path for e in published if e.table == "embeddings"],
        }
        report["cameras"] = sorted(
            {
                c
                for e in published
                if e.table == "frames"
                for c in pq.read_table(lake / e.path, columns=["camera"]).column("camera").unique().to_pylist()
            }
        )
        record = appended_record(parent, plan, by_stage[landing.ingest_key], frames_dummy)
        source_input = {**plan.input_record(), "operation": "append", "episodes_new": report["new_episodes"]}
        kill_point("append:before-commit")
        return extend_dataset(
            parent, "append", plan.name, record, published + folded.files, source_input, folded.artifacts, drop=folded.replaced
        )

    version, created = commit_version(root, build)
    return version, created, report


def embed_staging_dir(ingest_staging: str, info: EncoderInfo) -> str:
    """The staging directory of one encoder's embeddings in an append."""
    return ingest_staging.removesuffix("-ingest") + "-embed-" + info.name


@task(name="publish-append-qdrant", retries=2, retry_delay_seconds=[1, 3], cache_policy=NO_CACHE)
def publish_qdrant_increment_task(root: str, version_id: str, target, new_embeddings: list[str]) -> dict[str, Any]:
    from warehouse.publish import sync_qdrant

    return sync_qdrant(root, get_version(root, version_id), target, new_embeddings)


@task(name="publish-append-mongodb", retries=2, retry_delay_seconds=[1, 3], cache_policy=NO_CACHE)
def publish_mongo_increment_task(
    root: str, version_id: str, uri: str, database: str, collection: str, steps_files: list[str], cameras: dict[str, list[str]]
) -> dict[str, Any]:
    from flows.secrets import resolve_secret_block
    from warehouse.publish import sync_mongo

    return sync_mongo(root, get_version(root, version_id), resolve_secret_block(uri), database, collection, steps_files, cameras)


def _landed_then(version: Version, root: str, target: str, publish):
    """Publish to one target; a failure says that the version landed and how to catch the target up."""
    try:
        return publish()
    except RTCacheError as exc:
        raise RTCacheError(
            f"version {version.id} landed, but publishing it to {target} failed: {exc}; "
            f"catch the target up with: rtcache publish --root {root}"
        ) from None


@flow(name="append_episodes")
def append_episodes_flow(
    source: str,
    specs: Optional[list[str]] = None,
    root: str = ".rtcache",
    model_dir: Optional[str] = None,
    qdrant_url: Optional[str] = None,
    qdrant_path: Optional[str] = None,
    mongo_uri: Optional[SecretStr] = None,
    mongo_db: str = "rtcache",
    mongo_collection: str = "steps",
    publish: bool = True,
    device: str = "auto",
    batch_size: int = 64,
    pipeline_args: Optional[list[str]] = None,
    splits: Optional[list[str]] = None,
) -> dict[str, Any]:
    """Append a tfds RLDS directory's episodes (every split, or `splits`) to the memory as one new
    version (idempotent)."""
    from warehouse.publish import qdrant_target
    from warehouse.state import qdrant_targets_from_state, target_key

    t0 = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name: str, since: float) -> float:
        now = time.perf_counter()
        timings[name] = round(now - since, 3)
        return now

    if publish:
        from warehouse.state import read_state

        read_state(root)  # a malformed publish.json is refused before anything is committed
    plan = plan_append_task(source, specs or [], splits)
    infos = resolve_encoders_task(root, model_dir_for(root, model_dir))
    parent = current_version(root)
    lap_start = lap("plan", t0)
    stamp = f"staging/{time.time_ns()}-{os.getpid()}"
    stagings = [f"{stamp}-ingest"] + [embed_staging_dir(f"{stamp}-ingest", i) for i in infos]
    try:
        if already_appended(parent, plan):
            version, created = parent, False
            report = {
                "already_present": plan.source.expected_episodes,
                "new_episodes": 0,
                "reason": "this source was already appended",
            }
        else:
            lake_files = unify_task(plan, root, stagings[0], pipeline_args or [])
            lap_start = lap("unify", lap_start)
            staged = {stagings[0]: lake_files}
            for info, staging in zip(infos, stagings[1:]):
                staged[staging] = embed_new_task(
                    root, lake_files, stagings[0], info, staging, device, batch_size, pipeline_args or []
                )
            lap_start = lap("embed", lap_start)
            version, created, report = commit_append_task(root, plan, staged, infos)
            lap_start = lap("commit", lap_start)
    finally:
        for staging in stagings:
            remove_staging(lake_dir(root), staging)
    published: dict[str, Any] = {}
    if created and publish:
        targets = {target_key(root, target): target for target in qdrant_targets_from_state(root)}
        if qdrant_url or qdrant_path:
            target = qdrant_target(root, qdrant_url, qdrant_path)
            targets[target_key(root, target)] = target
        for key, target in targets.items():
            published[key] = _landed_then(
                version,
                root,
                key,
                lambda target=target: publish_qdrant_increment_task(root, version.id, target, report["new_files"]["embeddings"]),
            )
        if mongo_uri:
            published["mongodb"] = _landed_then(
                version,
                root,
                "mongodb",
                lambda: publish_mongo_increment_task(
                    root,
                    version.id,
                    mongo_uri,
                    mongo_db,
                    mongo_collection,
                    report["new_files"]["steps"],
                    {plan.name: report["cameras"]},
                ),
            )
        lap("publish", lap_start)
    rec = version.datasets[plan.name].to_dict() if plan.name in version.datasets else {}
    return {
        "version": version.id,
        "parent": version.parent,
        "content_hash": version.content_hash,
        "created": created,
        "dataset": plan.name,
        "source": plan.source.path,
        "source_episodes": plan.source.expected_episodes,
        "new_episodes": report.get("new_episodes", 0),
        "already_present": report.get("already_present", 0),
        "quarantined": report.get("quarantined", 0),
        "dataset_totals": {k: rec.get(k) for k in APPENDED_COUNTS},
        "encoders": [i.name for i in infos],
        "published": published,
        "timings_s": timings,
        "wall_s": round(time.perf_counter() - t0, 3),
    }
