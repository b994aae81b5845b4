"""A memory's vectors read into the page cache in runs, in the background, from its first query.

A cold query rescores ~350 rows scattered over its segment's embeddings file. Faulted in one after
another they cost ~0.12 ms each on this disk, and with the kernel's readahead on a fault reads an
8 MB window around its row (README "Open-X scale", "The cold pass, fault by fault"). Two things
make the first minutes of a fresh process cheap:

- a segment's rows are gathered with their reads queued together first (`Segment._gather`, lake/
  vectors.py `prefetch`) while the warmer has not read that segment yet: 344 cold rows of the 3M
  bench's biggest segment took 22-30 ms faulted page by page, 850-1,290 ms faulted with readahead,
  and ~5 ms prefetched; the maps stay advised random (a page missed still reads one page);
- a memory whose vectors fit in RAM (lake/ann.py `random_reads` is False) hands every indexed
  segment's runs to a `Warmer` at its first query, the largest segments first, and a segment's runs
  again, to go before the rest, when it is first searched in full (a probe reads 4 rows and does
  not count). Until it has read all it was given, a gather prefetches only the rows no earlier
  gather took (the calls cost ~2 us a row on cached pages); after, none.

One background thread reads them front to back, one 1 MB chunk at a time (`posix_fadvise(WILLNEED)`
for the chunk, then a one-byte `pread` of its last byte that waits for it), so at most one small
read of its own is queued before a query's; in the idle I/O class (`idle_io`), so the disk's
scheduler serves the query's reads first; and under SCHED_IDLE (`idle_cpu`): its kernel time (~0.25
s of CPU a GB read) never takes a core from a query's search threads. It therefore reads only while
the cores are otherwise idle. While it reads, a memory's query scans on its calling thread only
(runtime/memory.py), so under back-to-back queries the second core is the warmer's: the 1M bench's
first pass warmed 1.39-1.58 GB of 4.36 instead of 0.40-0.53, and its p99 after 100 queries fell
20.6-21.1 -> 9.6 ms (README "Open-X scale" (h)). Nothing is copied into the process or mapped by it: the
pages land in the page cache, where the segments' maps find them (the process's RSS does not grow).
A memory larger than RAM is not warmed: its pages would evict each other (README, the 10M run);
its gathers queue their fresh rows' reads together for good instead (lake/ann.py `Segment._gather`:
the 3M lake served as larger than RAM, evicted, first-pass p50 21.5-24.0 -> 9.2-9.8 ms).

Warming is a hint: a file that cannot be opened or read is skipped. The thread lives while it has
work and ends when its queue is empty (the next `add` starts another)."""

from __future__ import annotations

import os
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Sequence

from lake.vectors import Run

CHUNK = 1 << 20  # one read: small, so a query's reads never wait long behind one (1.6 GB/s here, 8 MB: 1.35)


class Warmer:
    """Reads runs of lake files into the page cache from one background thread, in the order they
    were queued (`first` ones before the rest), each (file, offset) range once."""

    def __init__(self, lake: Path, chunk: int = CHUNK):
        self.lake = Path(lake)
        self.chunk = int(chunk)
        self._todo: deque[tuple[str, int, int]] = deque()
        self._seen: set[tuple[str, int, int]] = set()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None  # set and cleared under the lock
        self.bytes_read = 0  # what it has asked the kernel for: the ranges' bytes, each once
        self.finished_at: float | None = None  # time.monotonic() when the queue last ran empty

    def add(self, runs: Sequence[Run], dim: int, first: bool = False) -> None:
        """Queue the runs' float16 rows (`dim` wide) to be read. A range queued before is not queued
        again; with `first` the runs go before everything still waiting (a range not read yet moves)."""
        items = list(dict.fromkeys((run.path, int(run.offset), int(run.rows) * int(dim) * 2) for run in runs))
        with self._lock:
            fresh = {item for item in items if item not in self._seen and item[2] > 0}
            self._seen.update(fresh)
            if first:
                waiting = set(self._todo)
                front = [item for item in items if item in fresh or item in waiting]
                moved = set(front)
                self._todo = deque(front + [item for item in self._todo if item not in moved])
            else:
                self._todo.extend(item for item in items if item in fresh)
            if self._todo and (self._thread is None or not self._thread.is_alive()):  # (not alive: a forked child)
                self.finished_at = None
                self._thread = threading.Thread(target=self._drain, name="rtcache-warm", daemon=True)
                self._thread.start()

    @property
    def finished(self) -> bool:
        """Whether every range queued so far has been read (or skipped: a file that could not be
        read). Read without the lock: a hint, and it only ever turns True for good once the memory
        has queued all its segments (at its first query, before any search)."""
        return not self._todo and self._thread is None

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the queue is read (True) or `timeout` seconds pass (False)."""
        with self._lock:
            thread = self._thread
        if thread is not None:
            thread.join(timeout)
        return thread is None or not thread.is_alive()

    def _drain(self) -> None:
        idle_io()
        idle_cpu()
        while True:
            with self._lock:
                if not self._todo:
                    self._thread = None  # the next add starts another
                    self.finished_at = time.monotonic()
                    return
                path, offset, length = self._todo.popleft()
            self._read_range(path, offset, length)

    def _read_range(self, path: str, offset: int, length: int) -> None:
        try:
            fd = os.open(self.lake / path, os.O_RDONLY)
        except OSError:
            return
        try:
            end = offset + length
            for start in range(offset, end, self.chunk):
                n = min(self.chunk, end - start)
                os.posix_fadvise(fd, start, n, os.POSIX_FADV_WILLNEED)  # the chunk's reads queued
                os.pread(fd, 1, start + n - 1)  # and waited for: its last page arrives with them
                self.bytes_read += n
        except OSError:
            return
        finally:
            os.close(fd)


def idle_io() -> bool:
    """Put the calling thread's I/O in the idle class (psutil's ionice on this thread's id: Linux
    sets it per thread), so the block layer serves a query's faults before the warmer's reads when
    both wait (mq-deadline, BFQ; `none` ignores classes). True when set."""
    import psutil

    idle = getattr(psutil, "IOPRIO_CLASS_IDLE", None)
    if idle is None or not sys.platform.startswith("linux"):
        return False
    try:
        psutil.Process(threading.get_native_id()).ionice(idle)
    except (psutil.Error, OSError):
        return False
    return True


def idle_cpu() -> bool:
    """Run the calling thread under SCHED_IDLE (Linux sets it per thread): it gets a core only when
    no other thread wants it. Why: the warmer's reads cost kernel time (page allocation, I/O
    submission), and on 2 cores a third runnable thread beside faiss's two search threads made a
    query wait for whichever of them was descheduled. Measured on the cached 3M lake, 100 warm
    queries while a thread read an evicted file in 8 MB chunks: p50 / p99 2.96 / 4.5 ms alone,
    4.0-4.6 / 27-35 ms beside the reader, 2.95-3.15 / 4.7-6.1 ms beside it under SCHED_IDLE
    (nice 19: 2.97-3.19 / 5.0-5.8 ms). Falls back to nice 19 where SCHED_IDLE is missing. True when set."""
    tid = threading.get_native_id()
    try:
        if hasattr(os, "SCHED_IDLE"):
            os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
        else:
            os.setpriority(os.PRIO_PROCESS, tid, 19)
    except (OSError, AttributeError):
        return False
    return True
