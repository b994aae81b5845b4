"""Publishing step records to MongoDB (pymongo): one document per step, `_id` "dataset/episode/step",
a unique compound index on (dataset, episode_id, step_id), unordered bulk upserts in batches."""

from __future__ import annotations

import os
from typing import Iterable, Optional, Sequence

import numpy as np

from lake.faults import kill_point
from warehouse.retry import with_retries
from warehouse.secrets import endpoint, reveal

DEFAULT_DB = "rtcache"
DEFAULT_COLLECTION = "steps"


def step_doc_id(dataset: str, episode_id: str, step_id: int) -> str:
    return f"{dataset}/{episode_id}/{step_id}"


class MongoStore:
    def __init__(self, uri, database: str = DEFAULT_DB, collection: str = DEFAULT_COLLECTION, timeout_ms: Optional[int] = None):
        """`uri`: a string or a SecretStr (warehouse/secrets.py); only its endpoint is ever kept."""
        import pymongo

        timeout_ms = timeout_ms or int(os.environ.get("RTCACHE_MONGO_TIMEOUT_MS", "3000"))
        self.endpoint = endpoint(uri)  # never the credentials
        self.client = pymongo.MongoClient(reveal(uri), serverSelectionTimeoutMS=timeout_ms, connectTimeoutMS=timeout_ms)
        self.coll = self.client[database][collection]

    def _call(self, fn, what: str):
        import pymongo.errors

        return with_retries(
            fn,
            self.endpoint,
            f"MongoDB ({what})",
            retry_on=(pymongo.errors.ConnectionFailure, pymongo.errors.ServerSelectionTimeoutError),
        )

    def ensure_indexes(self) -> None:
        import pymongo

        self._call(
            lambda: self.coll.create_index(
                [("dataset", pymongo.ASCENDING), ("episode_id", pymongo.ASCENDING), ("step_id", pymongo.ASCENDING)],
                unique=True,
                name="dataset_episode_step",
            ),
            "create_index",
        )

    def upsert_steps(self, docs: Sequence[dict], batch: Optional[int] = None) -> None:
        from pymongo import UpdateOne

        batch = batch or int(os.environ.get("RTCACHE_MONGO_BATCH", "1000"))
        for i in range(0, len(docs), batch):
            ops = [UpdateOne({"_id": d["_id"]}, {"$set": d}, upsert=True) for d in docs[i : i + batch]]
            self._call(lambda ops=ops: self.coll.bulk_write(ops, ordered=False), "bulk_write")
            kill_point("publish:mongo-batch")

    def count(self, dataset: Optional[str] = None) -> int:
        return self._call(lambda: self.coll.count_documents({"dataset": dataset} if dataset else {}), "count")

    def written_at(self, dataset: str, version: str) -> set[str]:
        """Ids of the dataset's documents already written for lake `version`."""
        return {
            d["_id"]
            for d in self._call(lambda: list(self.coll.find({"dataset": dataset, "lake_version": version}, {"_id": 1})), "find")
        }

    def existing(self, ids: Iterable[str]) -> set[str]:
        ids = list(ids)
        return {d["_id"] for d in self._call(lambda: list(self.coll.find({"_id": {"$in": ids}}, {"_id": 1})), "find")}

    def actions(self, dataset: str, episode_id: str, start: int, n: int) -> np.ndarray:
        docs = self._call(
            lambda: list(
                self.coll.find(
                    {"dataset": dataset, "episode_id": episode_id, "step_id": {"$gte": start, "$lt": start + n}},
                    {"step_id": 1, "action": 1},
                ).sort("step_id", 1)
            ),
            "find",
        )
        return np.asarray([d["action"] for d in docs], dtype=np.float32).reshape(-1, 7)

    def close(self) -> None:
        self.client.close()
