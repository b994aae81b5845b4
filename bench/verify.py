"""What checksums cost: `rtcache verify --lake` on a synthetic lake of `--frames` embedded frames (the
real schemas, float16 2176-d vectors, steps and episodes rows), in a fresh process with the lake's
pages evicted first where the OS lets us (posix_fadvise DONTNEED; warm otherwise, which the output
says), full (every SHA-256 recomputed) and `--quick` (sizes and footers); and what the write path pays
for hashing: the same embeddings file written through the hashing writer and plainly, in one run.

    .venv/bin/python bench/verify.py [--frames 1000000] [--json]

Prints MB/s of the full verify, its wall time against the quick one, and the write path's ratio."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench._lake import ENCODER, commit_synthetic_lake, disk_bytes, list16  # noqa: E402
from bench._report import print_result  # noqa: E402


def evict(root: Path) -> bool:
    """Drop the lake's pages from the page cache (fadvise DONTNEED; true when every file took it)."""
    ok = True
    for path in root.rglob("*"):
        if path.is_file():
            fd = os.open(path, os.O_RDONLY)
            try:
                os.fsync(fd)
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            except OSError:
                ok = False
            finally:
                os.close(fd)
    return ok


def timed_verify(root: Path, *extra: str) -> tuple[float, dict]:
    t = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "flows.cli", "verify", "--lake", "--root", str(root), "--json", *extra],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t
    if done.returncode != 0:
        raise SystemExit(f"verify failed ({done.returncode}): {done.stderr.strip()[:300]}")
    return wall, json.loads(done.stdout)


def write_path(n: int, seed: int) -> dict:
    """One embeddings file of n rows written through the hashing writer and plainly, alternately."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from lake.files import write_parquet
    from schemas.lake import EMBEDDINGS

    rng = np.random.default_rng(seed)
    v = rng.normal(0, 1, (n, 2176)).astype(np.float16)
    table = pa.table(
        {
            "dataset": ["d"] * n,
            "episode_id": [f"e{i // 30}" for i in range(n)],
            "step_id": pa.array(np.arange(n) % 30, pa.int32()),
            "camera": ["front"] * n,
            "encoder": [ENCODER] * n,
            "vector": list16(v),
        },
        schema=EMBEDDINGS,
    )
    best = {"hashed": 1e9, "plain": 1e9}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(3):
            t = time.perf_counter()
            write_parquet(Path(tmp) / "a.parquet", table, compression="none")
            best["hashed"] = min(best["hashed"], time.perf_counter() - t)
            t = time.perf_counter()
            pq.write_table(table, Path(tmp) / "b.parquet", compression="none")
            best["plain"] = min(best["plain"], time.perf_counter() - t)
        size = (Path(tmp) / "a.parquet").stat().st_size
    return {
        "write_rows": n,
        "write_mb": round(size / 1e6, 1),
        "write_plain_s": round(best["plain"], 3),
        "write_hashed_s": round(best["hashed"], 3),
        "write_hash_overhead_ratio": round(best["hashed"] / best["plain"], 3),
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=1_000_000)
    p.add_argument("--datasets", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep", default=None, help="work directory to keep (default: a temporary one)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    work = Path(args.keep or tempfile.mkdtemp(prefix="rtcache-bench-verify-"))
    root = work / "root"
    rng = np.random.default_rng(args.seed)
    per = args.frames // args.datasets

    def blocks():
        for d in range(args.datasets):
            v = rng.normal(0, 1, (per, 2176)).astype(np.float32)
            yield f"ds{d:02d}", v / np.linalg.norm(v, axis=1, keepdims=True)

    t = time.perf_counter()
    frames = commit_synthetic_lake(str(root), blocks(), args.seed)
    build_s = time.perf_counter() - t
    cold = evict(root)
    full_s, full = timed_verify(root)
    evict(root)
    quick_s, _ = timed_verify(root, "--quick")
    lake_mb = disk_bytes(root / "lake") / 1e6
    result = {
        "frames": frames,
        "lake_mb": round(lake_mb, 1),
        "files": full["files"],
        "pages_evicted": cold,
        "lake_write_s": round(build_s, 1),
        "verify_full_s": round(full_s, 2),
        "verify_full_mb_per_s": round(full["bytes_hashed"] / 1e6 / full_s, 1),
        "hash_only_mb_per_s": full["hash_mb_per_s"],
        "verify_quick_s": round(quick_s, 2),
        "full_over_quick_ratio": round(full_s / quick_s, 2),
        **write_path(min(65536, frames), args.seed),
    }
    print_result(result, args.json)


if __name__ == "__main__":
    main()
