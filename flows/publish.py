"""The publish flow: a lake version's embeddings to Qdrant and its steps to MongoDB, each a task
retried with backoff; the lake is only read. Re-running completes a publish killed half-way (ids are
derived, upserts are idempotent)."""

from __future__ import annotations

from typing import Any, Optional

from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from pydantic import SecretStr

from catalog.versions import get_version
from flows.secrets import resolve_secret_block
from warehouse.mongo import DEFAULT_COLLECTION, DEFAULT_DB
from warehouse.publish import publish_mongo, qdrant_target, sync_qdrant
from warehouse.state import record_state


@task(name="publish-qdrant", retries=2, retry_delay_seconds=[1, 3], cache_policy=NO_CACHE)
def publish_qdrant_task(root: str, version_id: str, url: Optional[str], path: Optional[str]) -> dict[str, Any]:
    """An explicit publish: the whole version, and the store becomes this root's."""
    return sync_qdrant(root, get_version(root, version_id), qdrant_target(root, url, path), claim=True)


@task(name="publish-mongodb", retries=2, retry_delay_seconds=[1, 3], cache_policy=NO_CACHE)
def publish_mongo_task(root: str, version_id: str, uri: str, database: str, collection: str) -> dict[str, Any]:
    result = publish_mongo(root, get_version(root, version_id), resolve_secret_block(uri), database, collection)
    record_state(root, f"mongodb:{result['endpoint']}/{database}/{collection}", result)  # the endpoint: no credentials
    return result


@flow(name="publish")
def publish_flow(
    root: str = ".rtcache",
    version: Optional[str] = None,
    qdrant_url: Optional[str] = None,
    qdrant_path: Optional[str] = None,
    mongo_uri: Optional[SecretStr] = None,
    mongo_db: str = DEFAULT_DB,
    mongo_collection: str = DEFAULT_COLLECTION,
) -> dict[str, Any]:
    """Publish to Qdrant (a server by URL, else embedded local mode under ROOT) and, given a URI, MongoDB."""
    to_publish = get_version(root, version)
    out: dict[str, Any] = {"version": to_publish.id, "qdrant": publish_qdrant_task(root, to_publish.id, qdrant_url, qdrant_path)}
    if mongo_uri:
        out["mongodb"] = publish_mongo_task(root, to_publish.id, mongo_uri, mongo_db, mongo_collection)
    return out
