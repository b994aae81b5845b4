"""Publishing a lake version's memory: embeddings -> Qdrant points, steps -> MongoDB documents; the
published state per target (what version went where) in ROOT/publish.json; and verification."""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any, Iterator, Optional

import numpy as np
import pyarrow.parquet as pq

from catalog.versions import Version
from lake.faults import kill_point
from lake.files import lake_dir
from schemas.errors import RTCacheError
from warehouse.mongo import MongoStore, step_doc_id
from warehouse.qdrant import QdrantStore, QdrantTarget, point_id
from warehouse.secrets import endpoint
from warehouse.state import check_identity, read_state, record_state, state_version, target_endpoint, target_key


def default_qdrant_path(root: str) -> str:
    return str(Path(root) / "qdrant")


def qdrant_target(root: str, url: Optional[str] = None, path: Optional[str] = None) -> QdrantTarget:
    return QdrantTarget(url=url) if url else QdrantTarget(path=str(Path(path or default_qdrant_path(root)).resolve()))


def _embedding_batches(
    root: str, version: Version, encoder: str, batch: int = 256, only: Optional[set[str]] = None
) -> Iterator[tuple[list[dict], np.ndarray]]:
    outputs = set(version.artifacts.embeddings[encoder].outputs)
    for entry in version.files("embeddings"):
        if entry.path not in outputs or (only is not None and entry.path not in only):
            continue
        parquet = pq.ParquetFile(lake_dir(root) / entry.path)
        for record_batch in parquet.iter_batches(batch_size=batch):
            rows = record_batch.select(["dataset", "episode_id", "step_id", "camera"]).to_pylist()
            vec = record_batch.column("vector")
            yield rows, vec.values.to_numpy(zero_copy_only=False).reshape(len(rows), -1)


def publish_qdrant(
    root: str, version: Version, target: QdrantTarget, only: Optional[set[str]] = None, claim: bool = False
) -> dict[str, Any]:
    """Upsert the version's embeddings (or only those in the files `only` names: an append's).
    The store must be this root's (state.check_identity), unless `claim`: an explicit publish
    takes the store over."""
    store = QdrantStore(target)
    try:
        recorded = read_state(root).get(target_key(root, target))
        if not claim:
            check_identity(root, target, store.identity(), recorded)
        store_id = store.claim(str(Path(root).resolve()))
        out = {}
        for encoder, art in version.artifacts.embeddings.items():
            name = store.ensure_collection(encoder, art.dim)
            n = already = 0
            for rows, vectors in _embedding_batches(root, version, encoder, only=only):
                ids = [point_id(r["dataset"], r["episode_id"], int(r["step_id"]), r["camera"]) for r in rows]
                held = store.written_at(name, ids, version.id)
                keep = [i for i, pid in enumerate(ids) if pid not in held]
                if keep:
                    store.upsert(name, [rows[i] for i in keep], vectors[keep], version.id)
                n += len(keep)
                already += len(rows) - len(keep)
                kill_point("publish:qdrant-batch")
            out[encoder] = {"collection": name, "points": n, "points_already_written": already}
        return {
            "endpoint": target_endpoint(root, target),
            "version": version.id,
            "collections": out,
            "incremental": only is not None,
            "store_id": store_id,
        }
    finally:
        store.close()


def _step_doc(
    version: Version, ds: str, episode_id: str, step_id: int, timestamp: float, action, language, cams, frame_step: int
) -> dict:
    return {
        "_id": step_doc_id(ds, episode_id, step_id),
        "dataset": ds,
        "episode_id": episode_id,
        "step_id": int(step_id),
        "t": float(timestamp),
        "action": [float(x) for x in action],
        "language": language,
        "lake_version": version.id,
        "frames": {c: point_id(ds, episode_id, int(frame_step), c) for c in cams},  # the stored frame it shows
    }


def step_documents(con, version: Version, dataset: str) -> list[dict]:
    """Mongo documents of one dataset's steps, read through an open catalog connection."""
    cams = [r[0] for r in con.execute("SELECT DISTINCT camera FROM frames WHERE dataset = ? ORDER BY 1", [dataset]).fetchall()]
    rows = con.execute(
        """SELECT episode_id, step_id, t, action, language_instruction, frame_step FROM steps
                          WHERE dataset = ? ORDER BY episode_id, step_id""",
        [dataset],
    ).fetchall()
    return [_step_doc(version, dataset, ep, st, t, act, lang, cams, fs) for ep, st, t, act, lang, fs in rows]


def step_documents_from_files(root: str, version: Version, steps_files: list[str], cameras: dict[str, list[str]]) -> list[dict]:
    """Mongo documents of the steps in some files (an append's), without reading the rest of the lake."""
    docs = []
    for rel in steps_files:
        table = pq.read_table(
            lake_dir(root) / rel,
            columns=["dataset", "episode_id", "step_id", "t", "action", "language_instruction", "frame_step"],
        )
        docs += [
            _step_doc(
                version,
                r["dataset"],
                r["episode_id"],
                r["step_id"],
                r["t"],
                r["action"],
                r["language_instruction"],
                cameras.get(r["dataset"], []),
                r["frame_step"],
            )
            for r in table.to_pylist()
        ]
    return docs


def publish_mongo_files(
    root: str, version: Version, uri: str, database: str, collection: str, steps_files: list[str], cameras: dict[str, list[str]]
) -> dict[str, Any]:
    store = MongoStore(uri, database, collection)
    try:
        store.ensure_indexes()
        docs = step_documents_from_files(root, version, steps_files, cameras)
        store.upsert_steps(docs)
        return {
            "endpoint": store.endpoint,
            "database": database,
            "collection": collection,
            "version": version.id,
            "documents": len(docs),
            "incremental": True,
        }
    finally:
        store.close()


def publish_mongo(root: str, version: Version, uri: str, database: str, collection: str) -> dict[str, Any]:
    from catalog.duck import connect

    store = MongoStore(uri, database, collection)
    con, _ = connect(root, version.id)
    try:
        store.ensure_indexes()
        n = already = 0
        for dataset, record in version.datasets.items():
            if record.status != "ingested":
                continue
            docs = step_documents(con, version, dataset)
            held = store.written_at(dataset, version.id)  # a publish killed half-way resumes from them
            todo = [d for d in docs if d["_id"] not in held]
            store.upsert_steps(todo)
            n += len(todo)
            already += len(docs) - len(todo)
        return {
            "endpoint": store.endpoint,
            "database": database,
            "collection": collection,
            "version": version.id,
            "documents": n,
            "documents_already_written": already,
        }
    finally:
        con.close()
        store.close()


def verify(
    root: str,
    version: Version,
    target: Optional[QdrantTarget],
    mongo: Optional[tuple[str, str, str]],
    sample: int = 20,
    seed: int = 0,
) -> dict[str, Any]:
    """Counts per dataset and camera in the lake, Qdrant and MongoDB, plus a sample of ids looked up."""
    from catalog.duck import connect

    con, _ = connect(root, version.id)
    emb = con.execute("SELECT encoder, dataset, camera, count(*) FROM embeddings GROUP BY ALL ORDER BY ALL").fetchall()
    steps = con.execute("SELECT dataset, count(*) FROM steps GROUP BY ALL ORDER BY ALL").fetchall()
    rng = random.Random(seed)
    checks: list[dict[str, Any]] = []
    ok = True
    if target is not None:
        store = QdrantStore(target)
        try:
            from warehouse.qdrant import collection_name

            recorded = read_state(root).get(target_key(root, target))
            try:
                check_identity(root, target, store.identity(), recorded)
                identity_ok, problem = True, None
            except RTCacheError as exc:
                identity_ok, problem = False, str(exc)
            ok &= identity_ok
            checks.append(
                {
                    "store": "qdrant",
                    "dataset": None,
                    "camera": None,
                    "check": "identity",
                    "store_id": (recorded or {}).get("store_id"),
                    "problem": problem,
                    "ok": identity_ok,
                }
            )

            for enc, ds, cam, n in emb:
                name = collection_name(enc)
                exists = store.client.collection_exists(name)
                got = store.count(name, ds, cam) if exists else 0
                keys = con.execute(
                    "SELECT episode_id, step_id FROM embeddings WHERE encoder = ? AND dataset = ? AND camera = ?", [enc, ds, cam]
                ).fetchall()
                picked = rng.sample(keys, min(sample, len(keys)))
                ids = [point_id(ds, ep, int(st), cam) for ep, st in picked]
                found = store.existing(name, ids) if exists else set()
                missing = [f"{ds}/{ep}/{st}/{cam}" for (ep, st), i in zip(picked, ids) if i not in found]
                good = got == n and not missing
                ok &= good
                checks.append(
                    {
                        "store": "qdrant",
                        "encoder": enc,
                        "dataset": ds,
                        "camera": cam,
                        "lake": n,
                        "store_count": got,
                        "sampled": len(ids),
                        "missing": missing[:5],
                        "ok": good,
                    }
                )
        finally:
            store.close()
    if mongo is not None:
        m = MongoStore(*mongo)
        try:
            for ds, n in steps:
                got = m.count(ds)
                keys = con.execute("SELECT episode_id, step_id FROM steps WHERE dataset = ?", [ds]).fetchall()
                picked = rng.sample(keys, min(sample, len(keys)))
                ids = [step_doc_id(ds, ep, int(st)) for ep, st in picked]
                found = m.existing(ids)
                missing = [i for i in ids if i not in found]
                good = got == n and not missing
                ok &= good
                checks.append(
                    {
                        "store": "mongodb",
                        "dataset": ds,
                        "lake": n,
                        "store_count": got,
                        "sampled": len(ids),
                        "missing": missing[:5],
                        "ok": good,
                    }
                )
        finally:
            m.close()
    con.close()
    return {"version": version.id, "ok": ok, "checks": checks}


def _incremental(held: Optional[str], version: Version, appended) -> bool:
    return appended is not None and held is not None and held == version.parent


def sync_qdrant(
    root: str, version: Version, target: QdrantTarget, appended: Optional[list[str]] = None, claim: bool = False
) -> dict[str, Any]:
    """Bring one Qdrant target to `version`: nothing when it already holds it, only the `appended`
    embeddings files when it holds the parent, everything otherwise (a catch-up). `claim`: an
    explicit publish, which may take over a store this root does not own."""
    key = target_key(root, target)
    held = state_version(root, key)
    if held == version.id and not claim:
        return {"endpoint": target_endpoint(root, target), "version": version.id, "skipped": "already holds this version"}
    result = publish_qdrant(root, version, target, set(appended) if _incremental(held, version, appended) else None, claim)
    record_state(root, key, result)
    return result


def sync_mongo(
    root: str,
    version: Version,
    uri: str,
    database: str,
    collection: str,
    appended_steps: Optional[list[str]] = None,
    cameras: Optional[dict[str, list[str]]] = None,
) -> dict[str, Any]:
    """The same rule for a MongoDB collection (the appended steps files when it holds the parent)."""
    key = f"mongodb:{endpoint(uri)}/{database}/{collection}"
    held = state_version(root, key)
    if held == version.id:
        return {"endpoint": endpoint(uri), "version": version.id, "skipped": "already holds this version"}
    if _incremental(held, version, appended_steps):
        result = publish_mongo_files(root, version, uri, database, collection, appended_steps, cameras or {})
    else:
        result = publish_mongo(root, version, uri, database, collection)
    record_state(root, key, result)
    return result
