"""The embed flow: resolve the encoder (fail before any work) -> embed frames not yet embedded with
these weights (RunInference) -> commit one version with the new embeddings."""

from __future__ import annotations

import os
import time
from typing import Any, Optional

from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from catalog.artifacts import EmbeddingsArtifact
from catalog.drafts import add_files, dummy_frames
from catalog.settings import model_dir_for, remember_model_dir
from catalog.versions import Version, commit_version, get_version
from lake.files import FileEntry, lake_dir, publish_staged, remove_staging
from schemas.defaults import DEFAULT_ENCODER
from schemas.errors import RTCacheError
from transforms.encoders import EncoderInfo, resolve_encoder
from transforms.tasks import FramesTask


@task(name="resolve-encoder", cache_policy=NO_CACHE)
def resolve_encoder_task(encoder: str, model_dir: Optional[str]) -> EncoderInfo:
    return resolve_encoder(encoder, model_dir)


def embeddings_artifact(version: Version, encoder: str) -> Optional[EmbeddingsArtifact]:
    return version.artifacts.embeddings.get(encoder)


def check_dimension(version: Version, info: EncoderInfo) -> None:
    art = embeddings_artifact(version, info.name)
    if art and art.dim != info.dim:
        raise RTCacheError(
            f"encoder {info.name!r} gives {info.dim}-d vectors but the embeddings stored under that name in "
            f"{version.id} are {art.dim}-d; embed under another encoder name"
        )


def frames_to_embed(version: Version, info: EncoderInfo, root: str) -> list[FramesTask]:
    """Frames files of the version not yet embedded with this encoder and these weights."""
    art = embeddings_artifact(version, info.name)
    done = set(art.files) if art and art.weights_hash == info.weights_hash else set()
    lake = lake_dir(root)
    return [FramesTask(e.dataset, str(lake / e.path), e.path) for e in version.files("frames") if e.path not in done]


@task(name="plan-embed", cache_policy=NO_CACHE)
def plan_embed_task(root: str, info: EncoderInfo) -> tuple[Version, list[FramesTask]]:
    version = get_version(root)
    check_dimension(version, info)
    return version, frames_to_embed(version, info, root)


@task(name="run-embed-pipeline", cache_policy=NO_CACHE)
def embed_pipeline_task(
    tasks: list[FramesTask], info: EncoderInfo, root: str, staging: str, device: str, batch_size: int, pipeline_args: list[str]
) -> list[FileEntry]:
    if not tasks:
        return []
    from transforms.embed import run_embed_pipeline  # Beam and torch: only when there is work

    return run_embed_pipeline(tasks, info, str(lake_dir(root)), staging, device, batch_size, pipeline_args)


@task(name="commit-embed", cache_policy=NO_CACHE)
def commit_embed_task(
    root: str, info: EncoderInfo, tasks: list[FramesTask], files: list[FileEntry], staging: str
) -> tuple[Version, bool]:
    def build(parent: Optional[Version]):
        if parent is None:
            raise RTCacheError("the lake has no version to embed")
        check_dimension(parent, info)
        published = publish_staged(lake_dir(root), files, staging)  # under the commit lock (see gc)
        old = embeddings_artifact(parent, info.name)
        same_weights = old is not None and old.weights_hash == info.weights_hash
        old_outputs = set(old.outputs) if old is not None and not same_weights else set()
        present = {e.path: e.dataset for e in parent.files("frames")}
        done = {f: d for f, d in (old.files.items() if same_weights else []) if f in present}
        done.update({t.rel_path: t.dataset for t in tasks if t.rel_path in present})
        new_embeddings = [e for e in published if e.table == "embeddings"]
        stored = {e.path for e in parent.files("embeddings")}
        outputs = [p for p in (old.outputs if same_weights else ()) if p in stored]
        art = EmbeddingsArtifact(
            dim=info.dim,
            weights_hash=info.weights_hash,
            dtype="float16",
            tiny=info.tiny,
            files=done,
            outputs=tuple(sorted(set(outputs) | {e.path for e in new_embeddings})),
        )
        return add_files(
            parent, "embed", published, parent.artifacts.with_embeddings(info.name, art), drop=lambda e: e.path in old_outputs
        )

    version, created = commit_version(root, build)
    remove_staging(lake_dir(root), staging)
    return version, created


@flow(name="embed")
def embed_flow(
    encoder: str = DEFAULT_ENCODER,
    model_dir: Optional[str] = None,
    root: str = ".rtcache",
    batch_size: int = 64,
    device: str = "auto",
    pipeline_args: Optional[list[str]] = None,
) -> dict[str, Any]:
    """Embed every lake frame not yet embedded with this encoder's weights; commit a new version."""
    t0 = time.perf_counter()
    model_dir = model_dir_for(root, model_dir)  # --model-dir, $RTCACHE_MODEL_DIR, or what this root remembers
    info = resolve_encoder_task(encoder, model_dir)
    parent, tasks = plan_embed_task(root, info)
    staging = f"staging/{time.time_ns()}-{os.getpid()}"
    try:
        files = embed_pipeline_task(tasks, info, root, staging, device, batch_size, pipeline_args or [])
        version, created = commit_embed_task(root, info, tasks, files, staging) if tasks else (parent, False)
    finally:
        remove_staging(lake_dir(root), staging)
    if info.part_dirs:
        remember_model_dir(root, model_dir, info.name, info.weights_hash)
    rows = {t: sum(f.rows for f in files if f.table == t) for t in ("embeddings", "quarantine")}
    dummies = dummy_frames(lake_dir(root), [e for e in parent.files("frames") if e.path in {t.rel_path for t in tasks}])
    return {
        "version": version.id,
        "parent": version.parent,
        "content_hash": version.content_hash,
        "created": created,
        "encoder": info.name,
        "dim": info.dim,
        "weights_hash": info.weights_hash,
        "tiny_random_weights": info.tiny,
        "frames_files_embedded": len(tasks),
        "frames_embedded": rows["embeddings"],
        "frames_quarantined": rows["quarantine"],
        "frames_dummy_skipped": dummies,
        "wall_s": round(time.perf_counter() - t0, 3),
    }
