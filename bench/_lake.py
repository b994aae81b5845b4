"""A synthetic lake with the real schemas, for the benches: embeddings (float16, 2176-d), steps and
episodes rows per dataset, committed as one version; the index stage then runs on it for real.
Episodes are 30 frames; every embedding has its steps row (the commit checks it)."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Iterable

import numpy as np
import pyarrow as pa

ENCODER = "dinov2-siglip"
ROWS_PER_FILE = 65536
EPISODE_LEN = 30


def list16(v: np.ndarray) -> pa.Array:
    n, d = v.shape
    return pa.ListArray.from_arrays(
        pa.array(np.arange(0, n * d + 1, d, dtype=np.int32)), pa.array(np.ascontiguousarray(v, np.float16).reshape(-1))
    )


def steps_table(ds: str, episodes: list[str], steps: list[int], rng, length: int = EPISODE_LEN) -> pa.Table:
    """Steps rows for synthetic embedded frames (small random actions)."""
    from schemas.lake import STEPS

    n = len(episodes)
    actions = rng.normal(0, 0.01, (n, 7)).astype(np.float32)
    return pa.table(
        {
            "dataset": [ds] * n,
            "episode_id": episodes,
            "step_id": pa.array(steps, pa.int32()),
            "t": pa.array(np.asarray(steps, np.float64) / 10.0),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(actions.reshape(-1)), 7),
            "is_first": pa.array(np.asarray(steps) == 0),
            "is_last": pa.array(np.asarray(steps) == length - 1),
            "is_terminal": pa.array(np.zeros(n, bool)),
            "language_instruction": [""] * n,
            "state": pa.nulls(n, pa.list_(pa.float32())),
            "frame_step": pa.array(steps, pa.int32()),
        },
        schema=STEPS,
    )


def episodes_table(ds: str, frames: int, length: int = EPISODE_LEN) -> pa.Table:
    from schemas.lake import EPISODES

    ids = [f"{ds}-{i:06d}" for i in range((frames + length - 1) // length)]
    n = len(ids)
    lengths = [min(length, frames - i * length) for i in range(n)]
    return pa.table(
        {
            "dataset": [ds] * n,
            "episode_id": ids,
            "n_steps": pa.array(lengths, pa.int32()),
            "source_n_steps": pa.array(lengths, pa.int32()),
            "source_hz": pa.array([10.0] * n, pa.float32()),
            "language_instruction": [""] * n,
            "source": ["synthetic"] * n,
            "split": ["train"] * n,
            "source_shard": ["synthetic"] * n,
            "record_index": pa.array(range(n), pa.int64()),
            "record_sha1": [hashlib.sha1(i.encode()).hexdigest() for i in ids],
        },
        schema=EPISODES,
    )


def commit_synthetic_lake(root: str, blocks: Iterable[tuple[str, np.ndarray]], seed: int = 0, camera: str = "front") -> int:
    """Write each (dataset, unit vectors [n, 2176]) as that dataset's embeddings, steps and episodes
    files and commit them as a version with an embeddings artifact; returns the frame count."""

    from catalog.artifacts import Artifacts, DatasetRecord, EmbeddingsArtifact
    from catalog.drafts import config_hash
    from catalog.versions import VersionDraft, commit_version
    from lake.files import FileEntry, lake_dir, write_table_file
    from schemas.lake import EMBEDDINGS

    lake = lake_dir(root)
    rng = np.random.default_rng(seed)
    files: list[FileEntry] = []
    records = {}
    dim = 0

    def write(table, ds, name, arrow):
        rel = f"data/{table}/dataset={ds}/part-{name}.parquet"
        (lake / rel).parent.mkdir(parents=True, exist_ok=True)
        size, digest = write_table_file(lake / rel, table, arrow)
        files.append(FileEntry(table, ds, rel, arrow.num_rows, size, digest))

    total = 0
    for ds, vectors in blocks:
        n_all, dim = vectors.shape
        for start in range(0, n_all, ROWS_PER_FILE):
            v = vectors[start : start + ROWS_PER_FILE]
            n = len(v)
            eps = [f"{ds}-{(start + i) // EPISODE_LEN:06d}" for i in range(n)]
            steps = [(start + i) % EPISODE_LEN for i in range(n)]
            write(
                "embeddings",
                ds,
                f"{start:09d}",
                pa.table(
                    {
                        "dataset": [ds] * n,
                        "episode_id": eps,
                        "step_id": pa.array(steps, pa.int32()),
                        "camera": [camera] * n,
                        "encoder": [ENCODER] * n,
                        "vector": list16(v),
                    },
                    schema=EMBEDDINGS,
                ),
            )
            write("steps", ds, f"{start:09d}", steps_table(ds, eps, steps, rng))
        write("episodes", ds, "e", episodes_table(ds, n_all))
        episodes = (n_all + EPISODE_LEN - 1) // EPISODE_LEN
        records[ds] = DatasetRecord(
            hz=10.0,
            kind="synthetic",
            status="ingested",
            reason=None,
            source="synthetic",
            input_hash=f"synthetic-{seed}-{ds}-{n_all}",
            spec_hash="",
            episodes_in=episodes,
            episodes_ingested=episodes,
            steps=n_all,
            frames=0,
        )  # embeddings without frames (no JPEGs)
        total += n_all

    def build(parent):
        tables: dict[str, list[FileEntry]] = {}
        for e in files:
            tables.setdefault(e.table, []).append(e)
        emb = sorted(e.path for e in files if e.table == "embeddings")
        art = Artifacts({ENCODER: EmbeddingsArtifact(dim=int(dim), weights_hash="synthetic", outputs=tuple(emb))})
        return VersionDraft("synthetic", records, tables, [], config_hash(records), art)

    commit_version(root, build)
    return total


def disk_bytes(path: str | Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())
