"""Append cost vs memory size: one new episode appended to memories of ~10k and ~1M frames.

Each memory is a real lab dataset (fixture bridge episodes, built with `build_memory` and the tiny
DINOv2+SigLIP encoder, 2176-d) plus synthetic background datasets whose embeddings, centroids and
sampled local indexes (and their ANN segments) are written straight into lake files (random unit
vectors, float16, the real schemas) and committed as a version. The append itself is the real flow (`append_episodes`: unify,
embed the new frames, fold centroids and local indexes, commit), model load excluded (the encoder is
warmed first). Publishing is off: embedded Qdrant local mode holds every point in RAM and is not a
1M-point store; against a server an append upserts only its own points.

Prints the append wall time at each size, their ratio (target <= 1.5), and the time from the start
of the append until a search returns the appended frame (target < 2 s at 1M).

    .venv/bin/python bench/append.py [--sizes 10000,1000000] [--json]"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "ERROR")

import numpy as np
import pyarrow as pa

from bench._lake import episodes_table, list16, steps_table
from bench._report import print_result

ENCODER = "dinov2-siglip"
S = 1000
ROWS_PER_FILE = 65536


def _vectors(rng, n, dim) -> np.ndarray:
    v = rng.standard_normal((n, dim), dtype=np.float32)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v.astype(np.float16)


def add_synthetic_background(root: str, frames: int, datasets: int, seed: int = 0) -> int:
    """Commit a version holding `frames` synthetic embedded frames over `datasets` datasets."""

    from catalog.artifacts import DatasetRecord
    from catalog.versions import VersionDraft, commit_version
    from lake.ann import AnnParams, write_dataset_segments
    from lake.files import FileEntry, lake_dir, write_table_file
    from schemas.lake import CENTROIDS, EMBEDDINGS, LOCAL_INDEX
    from transforms.sampling import priority, write_mmap_sidecars
    from transforms.tasks import IndexParams

    lake = lake_dir(root)
    rng = np.random.default_rng(seed)
    files: list[FileEntry] = []
    records = {}
    per = frames // datasets

    def write(table, ds, name, arrow):
        rel = f"data/{table}/dataset={ds}/part-{name}.parquet"
        (lake / rel).parent.mkdir(parents=True, exist_ok=True)
        size, digest = write_table_file(lake / rel, table, arrow)
        e = FileEntry(table, ds, rel, arrow.num_rows, size, digest)
        files.append(e)
        return e

    for d in range(datasets):
        ds = f"synthetic_{d:03d}"
        dim = 2176
        total = np.zeros(dim)
        best: list[tuple] = []
        for start in range(0, per, ROWS_PER_FILE):
            n = min(ROWS_PER_FILE, per - start)
            v = _vectors(rng, n, dim)
            eps = [f"{ds}-{(start + i) // 15:06d}" for i in range(n)]
            steps = [(start + i) % 15 for i in range(n)]
            t = pa.table(
                {
                    "dataset": [ds] * n,
                    "episode_id": eps,
                    "step_id": pa.array(steps, pa.int32()),
                    "camera": ["front"] * n,
                    "encoder": [ENCODER] * n,
                    "vector": list16(v),
                },
                schema=EMBEDDINGS,
            )
            write("embeddings", ds, f"{start:09d}", t)
            write("steps", ds, f"{start:09d}", steps_table(ds, eps, steps, rng, length=15))
            total += v.astype(np.float64).sum(0)
            pr = np.array([priority(0, ds, "front", e, s, "front") for e, s in zip(eps, steps)])
            keep = np.argsort(pr)[:S]
            best += [(pr[i], eps[i], steps[i], v[i]) for i in keep]
        best = sorted(best, key=lambda x: x[:3])[:S]
        mean = (total / per).tolist()
        write(
            "centroids",
            ds,
            "c",
            pa.table(
                {
                    "dataset": [ds, ds],
                    "camera": ["front", None],
                    "encoder": [ENCODER] * 2,
                    "count": [per, per],
                    "vector": [mean, mean],
                },
                schema=CENTROIDS,
            ),
        )
        write(
            "local_index",
            ds,
            "l",
            pa.table(
                {
                    "dataset": [ds] * len(best),
                    "camera": ["front"] * len(best),
                    "encoder": [ENCODER] * len(best),
                    "episode_id": [b[1] for b in best],
                    "step_id": pa.array([b[2] for b in best], pa.int32()),
                    "priority": [b[0] for b in best],
                    "vector": list16(np.stack([b[3] for b in best])),
                },
                schema=LOCAL_INDEX,
            ),
        )
        write("episodes", ds, "e", episodes_table(ds, per, 15))
        records[ds] = DatasetRecord(
            hz=10.0,
            kind="synthetic",
            status="ingested",
            reason=None,
            source="synthetic",
            input_hash=f"synthetic-{seed}-{d}-{per}",
            spec_hash="",
            episodes_in=per // 15,
            episodes_ingested=per // 15,
            steps=per,
            frames=0,
        )  # embeddings without frames (no JPEGs)

    def build(parent):
        art = parent.artifacts
        idx = art.index[ENCODER]
        params = IndexParams(ENCODER, idx.sample_size, idx.sampling, idx.seed, idx.clusters)
        sidecars = write_mmap_sidecars(lake, files, params)
        emb_paths = [e.path for e in files if e.table == "embeddings"]
        emb = art.embeddings[ENCODER]
        art = art.with_embeddings(ENCODER, dataclasses.replace(emb, outputs=tuple(sorted([*emb.outputs, *emb_paths]))))
        stats = dict(idx.datasets)
        for ds, cams in sidecars.items():
            n = records[ds].steps
            stats[ds] = {c: {**x, "frames": n, "fraction": x["rows"] / n} for c, x in cams.items() if c != "_dataset"}
        art = art.with_index(
            ENCODER,
            dataclasses.replace(
                idx,
                outputs=tuple(sorted([*idx.outputs, *(e.path for e in files if e.table != "embeddings")])),
                built_from=tuple(sorted([*idx.built_from, *emb_paths])),
                datasets=stats,
            ),
        )
        ann = art.ann.get(ENCODER)
        if ann is not None:  # the full-memory ANN segments, without their HNSW graphs: over random
            # vectors 20 graphs take ~50 min to build here, setup rather than the append measured;
            # a segment without a graph is scanned exactly (lake/ann.py)
            params = dataclasses.replace(AnnParams.from_record(ann.params), min_rows=2**62)
            for ds in records:
                mine = sorted(e.path for e in files if e.table == "embeddings" and e.dataset == ds)
                ann = ann.with_segments(ds, write_dataset_segments(lake, ENCODER, ds, mine, "synthetic", params), mine)
            art = art.with_ann(ENCODER, ann)
        tables = {t: list(es) for t, es in parent.tables.items()}
        for e in files:
            tables.setdefault(e.table, []).append(e)
        return VersionDraft("synthetic", {**parent.datasets, **records}, tables, parent.inputs, parent.config_hash, art)

    commit_version(root, build)
    return per * datasets


def measure(work: Path, size: int, lab: Path, new: Path, models: Path) -> dict:
    from catalog.duck import query
    from flows.append_episodes import append_episodes_flow
    from flows.build_memory import build_memory_flow
    from runtime.memory import Memory
    from transforms.encoders import load_encoder, resolve_encoder

    root = work / f"root-{size}"
    shutil.rmtree(root, ignore_errors=True)
    build_memory_flow(sources=[str(lab)], root=str(root), encoder=ENCODER, model_dir=str(models), sample_size=S, publish=False)
    lab_frames = query(root, "SELECT count(*) AS n FROM embeddings").to_pylist()[0]["n"]
    datasets = max(1, round(size / 50000))
    t = time.perf_counter()
    background = add_synthetic_background(str(root), size - lab_frames, datasets)
    setup_s = time.perf_counter() - t
    load_encoder(resolve_encoder(ENCODER, str(models)))  # model load excluded from the append's time
    t0 = time.perf_counter()
    r = append_episodes_flow(source=str(new), root=str(root), model_dir=str(models), publish=False)
    append_s = time.perf_counter() - t0
    assert r["created"] and r["new_episodes"] == 1, r
    # the dataset filter prunes by partition: without it the sandboxed scan reads every vector of the
    # memory before the semi-join (74 s at 1M, measured)
    row = query(
        root,
        f"""SELECT e.episode_id, e.step_id, e.camera, e.vector FROM embeddings e
                          WHERE e.dataset = 'bridge' AND e.episode_id IN (
                              SELECT episode_id FROM episodes WHERE dataset = 'bridge' AND source = '{r["source"]}') LIMIT 1""",
    ).to_pylist()[0]
    mem = Memory.open(str(root), ENCODER)
    hits, _ = mem.search(np.asarray(row["vector"], np.float32), k=10, m=3, mode="hierarchical", camera=row["camera"])
    found_s = time.perf_counter() - t0
    best = [h for h in hits if h.score >= hits[0].score - 1e-6]
    assert (row["episode_id"], row["step_id"]) in {(h.episode_id, h.step_id) for h in best}, "appended frame not retrieved"
    hits, _ = mem.search(np.asarray(row["vector"], np.float32), k=10, m=3, mode="filtered", camera=row["camera"])
    best = [h for h in hits if h.score >= hits[0].score - 1e-3]  # float16 HNSW distances
    assert (row["episode_id"], row["step_id"]) in {(h.episode_id, h.step_id) for h in best}, (
        "appended frame not in filtered search"
    )
    steps = query(root, f"SELECT count(*) AS n FROM steps WHERE episode_id = '{row['episode_id']}'").to_pylist()[0]["n"]
    return {
        "frames": lab_frames + background,
        "datasets": datasets + 1,
        "append_s": append_s,
        "retrievable_s": found_s,
        "appended_steps": steps,
        "stages": r["timings_s"],
        "setup_s": setup_s,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="10000,1000000")
    p.add_argument("--json", action="store_true")
    p.add_argument("--keep", default=None, help="work directory to keep (default: a temporary one)")
    a = p.parse_args(argv)
    from prefect.testing.utilities import prefect_test_harness

    from transforms.encoders import write_tiny_models
    from transforms.fixtures import write_fixture

    work = Path(a.keep or tempfile.mkdtemp(prefix="rtcache-bench-append-"))
    sizes = [int(s) for s in a.sizes.split(",")]
    try:
        models = work / "models"
        if not models.is_dir():
            write_tiny_models(str(models))
        lab = write_fixture(work / "lab", "bridge", episodes=3, seed=0, image_size=128)
        new = write_fixture(work / "new", "bridge", episodes=1, seed=99, image_size=128)
        with prefect_test_harness(server_startup_timeout=120):
            results = {s: measure(work, s, lab, new, models) for s in sizes}
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)
    small, large = results[sizes[0]], results[sizes[-1]]
    out = {}
    for s, r in results.items():
        out[f"frames_{s}"] = r["frames"]
        out[f"append_s_{s}"] = round(r["append_s"], 3)
        out[f"retrievable_s_{s}"] = round(r["retrievable_s"], 3)
        out[f"stages_{s}"] = r["stages"]
    out["appended_steps"] = large["appended_steps"]
    out["ratio_large_to_small"] = round(large["append_s"] / small["append_s"], 3)
    out["target_ratio"] = 1.5
    out["target_retrievable_s"] = 2.0
    print_result(out, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
