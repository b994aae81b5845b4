"""The build flow: the whole memory from sources, the way a schedule rebuilds it.

    ingest -> embed -> centroids + local indexes -> publish (Qdrant, MongoDB)

Each stage is a Prefect task over the same flows the single commands run, and each is keyed by its
inputs through the version manifest: ingest by each dataset's input hash (shard checksums, spec,
schema), embed by the frames files and the encoder's weights hash, the index by its parameters and
the embeddings it was built from, publish by the version a target already holds. Re-running an
unchanged build therefore does no work and returns the same version. The run ends with a markdown
and a table artifact (per dataset counts, the version, each stage's wall time)."""

from __future__ import annotations

import time
from typing import Any, Optional

from prefect import flow, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.cache_policies import NO_CACHE
from pydantic import SecretStr

from catalog.settings import model_dir_for
from catalog.versions import get_version
from flows.embed import embed_flow
from flows.index import index_flow
from flows.ingest import ingest_flow
from schemas.defaults import DEFAULT_ENCODER
from warehouse.mongo import DEFAULT_COLLECTION, DEFAULT_DB


@task(name="ingest-stage", cache_policy=NO_CACHE)
def ingest_stage(
    sources: list[str], specs: list[str], root: str, pipeline_args: list[str], splits: Optional[list[str]] = None
) -> dict[str, Any]:
    return ingest_flow.fn(sources=sources, specs=specs, root=root, pipeline_args=pipeline_args, splits=splits)


@task(name="embed-stage", cache_policy=NO_CACHE)
def embed_stage(
    root: str, encoder: str, model_dir: Optional[str], batch_size: int, device: str, pipeline_args: list[str]
) -> dict[str, Any]:
    return embed_flow.fn(
        encoder=encoder, model_dir=model_dir, root=root, batch_size=batch_size, device=device, pipeline_args=pipeline_args
    )


@task(name="index-stage", cache_policy=NO_CACHE)
def index_stage(
    root: str, encoder: str, sample_size: int, sampling: str, seed: int, clusters: int, pipeline_args: list[str]
) -> dict[str, Any]:
    return index_flow.fn(
        root=root,
        encoder=encoder,
        sample_size=sample_size,
        sampling=sampling,
        seed=seed,
        clusters=clusters,
        pipeline_args=pipeline_args,
    )


@task(name="publish-qdrant-stage", retries=2, retry_delay_seconds=[1, 4], cache_policy=NO_CACHE)
def publish_qdrant_stage(root: str, version_id: str, url: Optional[str], path: Optional[str]) -> dict[str, Any]:
    from warehouse.publish import qdrant_target, sync_qdrant

    return sync_qdrant(root, get_version(root, version_id), qdrant_target(root, url, path))


@task(name="publish-mongodb-stage", retries=2, retry_delay_seconds=[1, 4], cache_policy=NO_CACHE)
def publish_mongo_stage(root: str, version_id: str, uri: str, database: str, collection: str) -> dict[str, Any]:
    from flows.secrets import resolve_secret_block
    from warehouse.publish import sync_mongo

    return sync_mongo(root, get_version(root, version_id), resolve_secret_block(uri), database, collection)


def build_summary(root: str, version_id: str, stages: dict[str, float]) -> tuple[list[dict[str, Any]], str]:
    """The per-dataset table and the markdown report of a build."""
    version = get_version(root, version_id)
    rows = [
        {
            "dataset": name,
            "status": d.status,
            "episodes": d.episodes_ingested,
            "steps": d.steps,
            "frames": d.frames,
            "quarantined": d.episodes_quarantined,
            "filtered": d.episodes_filtered,
            "version": version.id,
            "content_hash": version.content_hash[:16],
        }
        for name, d in sorted(version.datasets.items())
    ]
    cols = list(rows[0]) if rows else []
    markdown = [
        f"# RT-Cache memory build: {version.id}",
        "",
        f"- content hash `{version.content_hash}`",
        f"- parent {version.parent}",
        f"- created {version.created}",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
    ]
    markdown += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    markdown += ["", "| stage | wall s |", "|---|---|"] + [f"| {k} | {t:.2f} |" for k, t in stages.items()]
    return rows, "\n".join(markdown) + "\n"


@flow(name="build_memory")
def build_memory_flow(
    sources: list[str],
    specs: Optional[list[str]] = None,
    root: str = ".rtcache",
    encoder: str = DEFAULT_ENCODER,
    model_dir: Optional[str] = None,
    sample_size: int = 5000,
    sampling: str = "random",
    seed: int = 0,
    clusters: int = 16,
    batch_size: int = 64,
    device: str = "auto",
    publish: bool = True,
    qdrant_url: Optional[str] = None,
    qdrant_path: Optional[str] = None,
    mongo_uri: Optional[SecretStr] = None,
    mongo_db: str = DEFAULT_DB,
    mongo_collection: str = DEFAULT_COLLECTION,
    pipeline_args: Optional[list[str]] = None,
    splits: Optional[list[str]] = None,
) -> dict[str, Any]:
    """Rebuild the memory from `sources` (every split, or `splits`); a no-op returning the same
    version when nothing changed."""
    args = pipeline_args or []
    model_dir = model_dir_for(root, model_dir)
    stages: dict[str, float] = {}
    out: dict[str, Any] = {}

    def timed(name, fn, *args):
        started = time.perf_counter()
        result = fn(*args)
        stages[name] = round(time.perf_counter() - started, 3)
        return result

    from transforms.encoders import resolve_encoder

    resolve_encoder(encoder, model_dir)  # missing weights fail before any stage runs
    out["ingest"] = timed("ingest", ingest_stage, sources, specs or [], root, args, splits)
    out["embed"] = timed("embed", embed_stage, root, encoder, model_dir, batch_size, device, args)
    out["index"] = timed("index", index_stage, root, encoder, sample_size, sampling, seed, clusters, args)
    version_id = out["index"]["version"]
    if publish:
        out["qdrant"] = timed("publish_qdrant", publish_qdrant_stage, root, version_id, qdrant_url, qdrant_path)
        if mongo_uri:
            out["mongodb"] = timed(
                "publish_mongodb", publish_mongo_stage, root, version_id, mongo_uri, mongo_db, mongo_collection
            )
    rows, markdown = build_summary(root, version_id, stages)
    key = "rtcache-build"
    create_table_artifact(rows, key=key + "-datasets", description=f"datasets of {version_id}")
    create_markdown_artifact(markdown, key=key + "-report", description=f"build report of {version_id}")
    version = get_version(root, version_id)
    created = any(out[s].get("created") for s in ("ingest", "embed", "index"))
    return {
        "version": version.id,
        "parent": version.parent,
        "content_hash": version.content_hash,
        "created": created,
        "stages_s": stages,
        "datasets": rows,
        "report_markdown": markdown,
        **{k: out[k] for k in out},
    }
