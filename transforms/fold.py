"""Folding appended frames into a memory without rebuilding it: pure functions over Arrow tables.

- Centroids: an exact running mean, `c' = (n c + sum(new)) / (n + k)`, in float64, per dataset and per
  (dataset, camera).
- Local indexes: bottom-k (priority) sampling is a seeded reservoir: every frame has a fixed priority
  (transforms/index.py `priority`), the sample is the S smallest, so the sample after an append is the
  S smallest of (old sample + new frames), exactly what a rebuild from scratch would choose.
- Episodes already in the dataset (keyed by their source identity) are dropped from the new rows.

The cost of each is O(S + new frames + the appended dataset's episode keys), never O(memory)."""

from __future__ import annotations

from typing import Iterable, Optional

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from schemas.lake import CENTROIDS, LOCAL_INDEX
from transforms.sampling import ALL_CAMERAS, priority


def embedding_matrix(table: pa.Table) -> np.ndarray:
    """The `vector` column of an embeddings-shaped table as a float64 [n, d] array."""
    if table.num_rows == 0:
        return np.zeros((0, 0))
    vec = table.column("vector").combine_chunks()
    return vec.values.to_numpy(zero_copy_only=False).reshape(table.num_rows, -1).astype(np.float64)


def fold_centroids(old: pa.Table, new_embeddings: pa.Table, dataset: str, encoder: str) -> pa.Table:
    """New centroid rows of `dataset`: old rows (any subset of scopes) updated by the new frames."""
    old_rows = {(r["camera"]): r for r in old.to_pylist() if r["dataset"] == dataset}
    new = new_embeddings.filter(pc.equal(new_embeddings["dataset"], dataset))
    vectors = embedding_matrix(new)
    cams = new.column("camera").to_pylist()
    scopes: dict[Optional[str], list[int]] = {ALL_CAMERAS: list(range(len(cams)))}
    for i, c in enumerate(cams):
        scopes.setdefault(c, []).append(i)
    out = []
    for scope in sorted(set(scopes) | set(old_rows), key=lambda s: (s is not None, s or "")):
        rows = scopes.get(scope, [])
        prev = old_rows.get(scope)
        n = int(prev["count"]) if prev else 0
        total = np.asarray(prev["vector"], np.float64) * n if prev else 0.0
        if rows:
            total = total + vectors[rows].sum(axis=0)
        count = n + len(rows)
        if count == 0:
            continue
        out.append(
            {
                "dataset": dataset,
                "camera": scope,
                "encoder": encoder,
                "count": count,
                "vector": (np.asarray(total, np.float64) / count).tolist(),
            }
        )
    return pa.Table.from_pylist(out, schema=CENTROIDS)


def fold_local_index(
    old: pa.Table, new_embeddings: pa.Table, dataset: str, encoder: str, sample_size: int, seed: int
) -> pa.Table:
    """New local-index rows of `dataset`: per camera, the `sample_size` smallest priorities of the old
    sample and the new frames (ties broken as the index build breaks them)."""
    new = new_embeddings.filter(pc.equal(new_embeddings["dataset"], dataset))
    columns = new.select(["episode_id", "step_id", "camera"]).to_pydict()
    prios = [
        priority(seed, dataset, cam, ep, int(st), cam)
        for ep, st, cam in zip(columns["episode_id"], columns["step_id"], columns["camera"])
    ]
    fresh = pa.table(
        {
            "dataset": [dataset] * new.num_rows,
            "camera": columns["camera"],
            "encoder": [encoder] * new.num_rows,
            "episode_id": columns["episode_id"],
            "step_id": pa.array(columns["step_id"], pa.int32()),
            "priority": pa.array(prios, pa.float64()),
            "vector": new.column("vector"),
        },
        schema=LOCAL_INDEX,
    )
    old = old.filter(pc.equal(old["dataset"], dataset)).cast(LOCAL_INDEX)
    union = pa.concat_tables([old, fresh])
    kept = []
    for cam in sorted(set(union.column("camera").to_pylist())):
        sub = union.filter(pc.equal(union["camera"], cam))
        # SmallestPerKey in the build orders by (priority, episode_id, step_id, camera)
        sub = sub.sort_by([("priority", "ascending"), ("episode_id", "ascending"), ("step_id", "ascending")])
        kept.append(sub.slice(0, sample_size))
    return pa.concat_tables(kept) if kept else union.slice(0, 0)


def drop_episodes(table: pa.Table, episode_ids: Iterable[str]) -> pa.Table:
    """Rows of `table` whose episode_id is not in `episode_ids`."""
    ids = pa.array(sorted(set(episode_ids)), pa.string())
    if len(ids) == 0 or "episode_id" not in table.column_names:
        return table
    return table.filter(pc.invert(pc.is_in(table["episode_id"], value_set=ids)))
