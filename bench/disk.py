"""The disk a cold query reads from: a query's burst of row reads, at rest and after a large write.

    .venv/bin/python bench/disk.py [--dir DIR] [--write-gb 10] [--probes 10] [--gap-s 15] [--bursts 300] [--json]

A cold 3M query rescores ~344 rows of 2176 float16 (4,352 B) scattered over its segment's embeddings
file, their reads queued together (lake/vectors.py `prefetch`). `burst_ms` times such bursts on a
file whose pages it drops before and after. This bench writes `--write-gb` of random bytes to a file
under DIR (fsynced, its pages dropped), then probes that file `--probes` times, `--gap-s` apart, each
probe `--bursts` bursts 5 ms apart, and prints per probe (one line as each ends; with --json one
object at the end, the probes in its `probes`) the seconds since the write ended and a burst's
p50 / p99 / max ms, how many took over 20 ms and the slowest queueing and reading halves (the
queueing, posix_fadvise's submission, itself waits during a stall): whether a lake just written stalls a
serving process's first queries, and for how long (README "Open-X scale" (l); bench/retrieval.py
`settle` waits for it). The file is removed at the end."""

from __future__ import annotations

import argparse
import json
import mmap
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROW = 2176 * 2  # one float16 embedding row
BURST_ROWS = 344  # a 3M query's rescored rows


def burst_ms(
    path: Path, seed: int, bursts: int, rows: int = BURST_ROWS, gap_s: float = 0.005, halves: list | None = None
) -> list[float]:
    """`bursts` times, `rows` random ROW-sized rows of `path`, their reads queued together (posix_fadvise
    WILLNEED each) and then read: the ms each burst took. The file's pages are dropped before each.
    `halves`: each burst's (queueing ms, reading ms) appended to it: during a stall the queueing
    itself waits (lake/cold.py)."""
    rng, out = np.random.default_rng(seed), []
    fd = os.open(path, os.O_RDONLY)
    try:
        count = max(1, os.fstat(fd).st_size // ROW)
        for _ in range(bursts):
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            offsets = (np.sort(rng.choice(count, min(rows, count), replace=False)) * ROW).tolist()
            t = time.perf_counter()
            for off in offsets:
                os.posix_fadvise(fd, off, ROW, os.POSIX_FADV_WILLNEED)
            queued = time.perf_counter()
            for off in offsets:
                os.pread(fd, ROW, off)
            out.append((time.perf_counter() - t) * 1e3)
            if halves is not None:
                halves.append(((queued - t) * 1e3, (time.perf_counter() - queued) * 1e3))
            time.sleep(gap_s)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)
    return out


def summary(ms: list[float], halves: list | None = None, digits: int = 1) -> dict:
    """A probe's bursts (or `DiskWatch`'s reads): p50 / p99 / max ms and the count over 20 ms; with
    `halves`, the slowest queueing and reading halves too."""
    a = np.asarray(ms, float)
    out = {
        "p50_ms": round(float(np.percentile(a, 50)), digits),
        "p99_ms": round(float(np.percentile(a, 99)), digits),
        "max_ms": round(float(a.max()), digits),
        "over_20ms": int((a > 20).sum()),
    }
    if halves:
        h = np.asarray(halves, float)
        out["queue_max_ms"], out["read_max_ms"] = round(float(h[:, 0].max()), 1), round(float(h[:, 1].max()), 1)
    return out


def write_random(path: Path, gb: float, seed: int) -> float:
    """`gb` of random bytes (64 MB blocks, each distinct) written to `path` and fsynced, its pages
    dropped; returns the seconds it took."""
    block = bytearray(np.random.default_rng(seed).bytes(64 << 20))
    t = time.perf_counter()
    with open(path, "wb") as f:
        for i in range(max(1, int(gb * 1e9) // len(block))):
            block[:8] = i.to_bytes(8, "little")
            f.write(block)
        f.flush()
        os.fsync(f.fileno())
        os.posix_fadvise(f.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)
    return time.perf_counter() - t


class DiskWatch:
    """A thread that reads one 4 KB page of `path` every `gap_s` past the page cache (O_DIRECT, at
    random offsets), so each read times the device itself while something else runs: what a serving
    process's first queries met (bench/retrieval.py), at ~50 reads a second, too few to load the disk.
    Where O_DIRECT is refused (tmpfs), or with no `path`, it records nothing. `summary(since, until)`:
    the reads started in that window (monotonic seconds)."""

    PAGE = 4096

    def __init__(self, path: Path | None, seed: int, gap_s: float = 0.02):
        self.path, self.gap_s = path, gap_s
        self.rng = np.random.default_rng(seed)
        self.reads: list[tuple[float, float]] = []  # (start, ms)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="disk-watch", daemon=True)

    def start(self) -> "DiskWatch":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def __enter__(self) -> "DiskWatch":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        if self.path is None:
            return
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_DIRECT)
        except OSError:
            return
        buf = mmap.mmap(-1, self.PAGE)  # page-aligned, as O_DIRECT wants
        pages = max(1, os.fstat(fd).st_size // self.PAGE)
        try:
            while not self._stop.wait(self.gap_s):
                t = time.monotonic()
                try:
                    os.preadv(fd, [buf], int(self.rng.integers(0, pages)) * self.PAGE)
                except OSError:
                    return
                self.reads.append((t, (time.monotonic() - t) * 1e3))
        finally:
            os.close(fd)
            buf.close()

    def summary(self, since: float = 0.0, until: float = float("inf")) -> dict:
        ms = [m for t, m in self.reads if since <= t < until]
        return {"reads": len(ms), **summary(ms, digits=2)} if ms else {"reads": 0}


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--dir", default=None, help="where to write the file (default: the temp dir)")
    p.add_argument("--write-gb", type=float, default=10.0)
    p.add_argument("--probes", type=int, default=10)
    p.add_argument("--gap-s", type=float, default=15.0)
    p.add_argument("--bursts", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    fd, name = tempfile.mkstemp(prefix="rtcache-disk-", dir=a.dir)
    os.close(fd)
    path = Path(name)
    try:
        result = {"wrote_gb": a.write_gb, "write_s": round(write_random(path, a.write_gb, a.seed), 1), "probes": []}
        _say(a.json, {k: result[k] for k in ("wrote_gb", "write_s")})
        ended = time.monotonic()
        for i in range(a.probes):
            since = round(time.monotonic() - ended, 1)
            halves: list = []
            ms = burst_ms(path, a.seed + i, a.bursts, halves=halves)
            result["probes"].append({"since_write_s": since, **summary(ms, halves)})
            _say(a.json, result["probes"][-1])
            time.sleep(a.gap_s)
    finally:
        path.unlink(missing_ok=True)
    if a.json:
        print(json.dumps(result))
    return 0


def _say(quiet: bool, row: dict) -> None:
    """One line as a step ends, unless the whole result is printed as one JSON object at the end."""
    if not quiet:
        print("  ".join(f"{k}={v}" for k, v in row.items()), flush=True)


if __name__ == "__main__":
    sys.exit(main())
