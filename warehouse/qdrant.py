"""Publishing embeddings to Qdrant: one collection per encoder, cosine, payload indexes on dataset and
camera, UUID5 point ids (re-publishing is idempotent), batched upserts. A server (--qdrant-url, API key
from $RTCACHE_QDRANT_API_KEY, never logged) gets HNSW and int8 scalar quantization with rescoring;
embedded local mode (--qdrant-path) is exact and ignores both, which is logged."""

from __future__ import annotations

import logging
import os
import re
import uuid
from dataclasses import dataclass
from typing import Iterable, Optional, Sequence

import numpy as np

from warehouse.retry import StoreUnavailableError, with_retries

log = logging.getLogger("rtcache.qdrant")
POINT_NAMESPACE = uuid.UUID("6f1c9b52-5a0e-4b8e-9a57-7d2f0c1e4a11")  # fixed: ids are stable across runs
# Every store RT-Cache publishes to carries its identity: one point in this collection, holding the
# store's id and the root that owns it, so a root never writes into a store that is not its own.
IDENTITY_COLLECTION = "rtcache_store"
IDENTITY_POINT = str(uuid.uuid5(POINT_NAMESPACE, "store-identity"))


def point_id(dataset: str, episode_id: str, step_id: int, camera: str) -> str:
    return str(uuid.uuid5(POINT_NAMESPACE, f"{dataset}/{episode_id}/{step_id}/{camera}"))


def redacted_url(url: str) -> str:
    """A server URL as it may be shown: no user or password."""
    from urllib.parse import urlsplit, urlunsplit

    parts = urlsplit(url)
    return urlunsplit(parts._replace(netloc=parts.netloc.rsplit("@", 1)[-1]))


def collection_name(encoder: str) -> str:
    return "rtcache_" + re.sub(r"[^A-Za-z0-9_-]+", "_", encoder)


@dataclass(frozen=True)
class QdrantTarget:
    url: Optional[str] = None
    path: Optional[str] = None

    @property
    def endpoint(self) -> str:
        """How the target is named in publish.json and reports: a URL without credentials, or
        `local:<path>` (relative to the root when the store lives inside it: see publish.py)."""
        return redacted_url(self.url) if self.url else f"local:{self.path}"

    @property
    def is_server(self) -> bool:
        return self.url is not None


class QdrantStore:
    def __init__(self, target: QdrantTarget, timeout_s: int = 10):
        from qdrant_client import QdrantClient

        self.target = target
        try:
            if target.url:
                self.client = QdrantClient(
                    url=target.url,
                    api_key=os.environ.get("RTCACHE_QDRANT_API_KEY") or None,
                    timeout=timeout_s,
                    check_compatibility=False,
                )
            else:
                os.makedirs(target.path, exist_ok=True)
                self.client = QdrantClient(path=target.path)
        except Exception as exc:  # a held lock, a bad URL, a folder we cannot write: one line naming it
            cause = " ".join(str(exc).split())[:200] or type(exc).__name__
            raise StoreUnavailableError(f"Qdrant at {target.endpoint} cannot be opened: {cause}") from None

    def _call(self, fn, what: str):
        return with_retries(fn, self.target.endpoint, f"Qdrant ({what})")

    def ensure_collection(self, encoder: str, dim: int) -> str:
        from qdrant_client import models

        name = collection_name(encoder)
        if not self._call(lambda: self.client.collection_exists(name), "collection_exists"):
            kwargs = {}
            on_disk = False
            if self.target.is_server:  # README "When the memory outgrows one machine"
                on_disk = True  # float32 originals on disk, read only to rescore; int8 codes in RAM
                kwargs = dict(
                    shard_number=int(os.environ.get("RTCACHE_QDRANT_SHARDS", "1")),
                    replication_factor=int(os.environ.get("RTCACHE_QDRANT_REPLICAS", "1")),
                    hnsw_config=models.HnswConfigDiff(m=32, ef_construct=128),
                    quantization_config=models.ScalarQuantization(
                        scalar=models.ScalarQuantizationConfig(type=models.ScalarType.INT8, quantile=0.99, always_ram=True)
                    ),
                )
            else:
                log.info("Qdrant local mode: exact search; HNSW, int8 quantization and payload indexes are not applied")
            self._call(
                lambda: self.client.create_collection(
                    name, vectors_config=models.VectorParams(size=dim, distance=models.Distance.COSINE, on_disk=on_disk), **kwargs
                ),
                "create_collection",
            )
            if self.target.is_server:  # local mode ignores keyword payload indexes (and warns)
                for field in ("dataset", "camera"):
                    self._call(
                        lambda f=field: self.client.create_payload_index(name, f, models.PayloadSchemaType.KEYWORD),
                        "payload index",
                    )
        else:
            info = self._call(lambda: self.client.get_collection(name), "get_collection")
            size = info.config.params.vectors.size
            if size != dim:
                from schemas.errors import RTCacheError

                raise RTCacheError(f"Qdrant collection {name} at {self.target.endpoint} holds {size}-d vectors, not {dim}")
        return name

    def upsert(self, name: str, rows: Sequence[dict], vectors: np.ndarray, version: str) -> None:
        from qdrant_client import models

        points = [
            models.PointStruct(
                id=point_id(r["dataset"], r["episode_id"], int(r["step_id"]), r["camera"]),
                vector=vectors[i].astype(np.float32).tolist(),
                payload={
                    "dataset": r["dataset"],
                    "episode_id": r["episode_id"],
                    "step_id": int(r["step_id"]),
                    "camera": r["camera"],
                    "lake_version": version,
                },
            )
            for i, r in enumerate(rows)
        ]
        self._call(lambda: self.client.upsert(name, points=points, wait=True), "upsert")

    def count(self, name: str, dataset: Optional[str] = None, camera: Optional[str] = None) -> int:
        from qdrant_client import models

        must = [
            models.FieldCondition(key=k, match=models.MatchValue(value=v))
            for k, v in (("dataset", dataset), ("camera", camera))
            if v
        ]
        flt = models.Filter(must=must) if must else None
        return self._call(lambda: self.client.count(name, count_filter=flt, exact=True).count, "count")

    def written_at(self, name: str, ids: Iterable[str], version: str) -> set[str]:
        """Of these point ids, those the store already holds as written for lake `version` (a
        publish killed half-way resumes from them: no vector travels twice)."""
        ids = list(ids)
        got = self._call(
            lambda: self.client.retrieve(name, ids=ids, with_payload=["lake_version"], with_vectors=False), "retrieve"
        )
        return {str(p.id) for p in got if (p.payload or {}).get("lake_version") == version}

    def existing(self, name: str, ids: Iterable[str]) -> set[str]:
        ids = list(ids)
        got = self._call(lambda: self.client.retrieve(name, ids=ids, with_payload=False, with_vectors=False), "retrieve")
        return {str(p.id) for p in got}

    def search(
        self, name: str, vector: np.ndarray, k: int, datasets: Optional[Sequence[str]] = None, camera: Optional[str] = None
    ) -> list[tuple[float, dict]]:
        from qdrant_client import models

        must = []
        if datasets:
            must.append(models.FieldCondition(key="dataset", match=models.MatchAny(any=list(datasets))))
        if camera:
            must.append(models.FieldCondition(key="camera", match=models.MatchValue(value=camera)))
        params = (
            models.SearchParams(hnsw_ef=max(128, k), quantization=models.QuantizationSearchParams(rescore=True, oversampling=2.0))
            if self.target.is_server
            else None
        )
        res = self._call(
            lambda: self.client.query_points(
                name,
                query=vector.astype(np.float32).tolist(),
                query_filter=models.Filter(must=must) if must else None,
                limit=k,
                with_payload=True,
                search_params=params,
            ),
            "query_points",
        )
        return [(float(p.score), dict(p.payload)) for p in res.points]

    def delete(self, name: str, ids: Sequence[str]) -> None:
        from qdrant_client import models

        self._call(lambda: self.client.delete(name, points_selector=models.PointIdsList(points=list(ids))), "delete")

    def identity(self) -> Optional[dict]:
        """{store_id, owner_root} of this store, or None when RT-Cache never published to it."""
        if not self._call(lambda: self.client.collection_exists(IDENTITY_COLLECTION), "collection_exists"):
            return None
        got = self._call(lambda: self.client.retrieve(IDENTITY_COLLECTION, ids=[IDENTITY_POINT], with_payload=True), "retrieve")
        return dict(got[0].payload) if got else None

    def claim(self, owner_root: str) -> str:
        """Make `owner_root` this store's owner (keeping its id, or giving it one); returns the id."""
        from qdrant_client import models

        current = self.identity()
        store_id = (current or {}).get("store_id") or str(uuid.uuid4())
        if current is None and not self._call(lambda: self.client.collection_exists(IDENTITY_COLLECTION), "collection_exists"):
            self._call(
                lambda: self.client.create_collection(
                    IDENTITY_COLLECTION, vectors_config=models.VectorParams(size=1, distance=models.Distance.DOT)
                ),
                "create_collection",
            )
        point = models.PointStruct(id=IDENTITY_POINT, vector=[1.0], payload={"store_id": store_id, "owner_root": owner_root})
        self._call(lambda: self.client.upsert(IDENTITY_COLLECTION, points=[point], wait=True), "upsert")
        return store_id

    def close(self) -> None:
        self.client.close()
