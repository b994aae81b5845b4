"""A memory's vectors read into the page cache in runs, in the background, from its first query.

A cold query rescores ~350 rows scattered over its segment's embeddings file, and each row it finds
cold costs a fault that reads the kernel's readahead window around it (8 MB on this disk; README
"Open-X scale", "The cold pass, fault by fault"): after the first 100 queries of a fresh 3M process
the slowest ones still paid a few of those (p99 28-57 ms on the slower machines), and the first
search of a dataset not searched before read most of its rows that way. The same bytes read in
order cost a fraction: this disk serves a few large reads far better than many small ones. So a
memory whose vectors fit in RAM (lake/ann.py `random_reads` is False) hands every indexed segment's
runs to a `Warmer` at its first query, the largest segments first, and a segment's runs again, to go
before the rest, when it is first searched in full (a probe reads 4 rows and does not count).

While the warmer reads, the segments' maps are advised random, so the first search of a segment
reads its ~350 rows page by page and not in 8 MB windows (the first query of a fresh 3M process
spent 0.65-1.05 s gathering its rows with readahead, 0.17-0.30 s without); from its first full
search on, a segment's maps read readahead windows again, which bring in the rows around the ones
its queries use while the warmer is still elsewhere (Segment.warm). Measured against the maps
advised random throughout and against readahead throughout: README "Open-X scale" (f).

One background thread reads them front to back, one chunk at a time (`posix_fadvise(WILLNEED)` for
the chunk, then a one-byte `pread` of its last byte that waits for it), so at most one chunk of its
own is queued before a query's fault, and in the idle I/O class (`idle_io`), so the disk's scheduler
serves the query's fault first. Nothing is copied into the process or mapped by it: the pages land
in the page cache, where the segments' maps find them (the process's RSS does not grow). A memory
larger than RAM is not warmed: its pages would evict each other (README, the 10M run).

Warming is a hint: a file that cannot be opened or read is skipped. The thread lives while it has
work and ends when its queue is empty (the next `add` starts another)."""

from __future__ import annotations

import os
import sys
import threading
from collections import deque
from pathlib import Path
from typing import Sequence

from lake.vectors import Run

CHUNK = 8 << 20  # one read: the disk's readahead window here (read_ahead_kb 8192)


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
                self._thread = threading.Thread(target=self._drain, name="rtcache-warm", daemon=True)
                self._thread.start()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the queue is read (True) or `timeout` seconds pass (False)."""
        with self._lock:
            thread = self._thread
        if thread is not None:
            thread.join(timeout)
        return thread is None or not thread.is_alive()

    def _drain(self) -> None:
        idle_io()
        while True:
            with self._lock:
                if not self._todo:
                    self._thread = None  # the next add starts another
                    return
                path, offset, length = self._todo.popleft()
            self._read(path, offset, length)

    def _read(self, path: str, offset: int, length: int) -> None:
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
