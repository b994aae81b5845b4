"""A cold query's row reads that never block the query's thread: the reads queued by a background
thread, the rows taken as they land, for as long as the query may wait.

On this machine's disk a burst of a cold query's reads stalls now and then for 100-260 ms (README
"Open-X scale" (l)). Two calls block through such a stall, and both were on the query's thread:
queueing the reads (posix_fadvise / madvise WILLNEED submit them, and submission waits while the
device's queue is full: the advice of 344 rows took up to 116 ms of a 262 ms burst right after an
8 GB write, `bench/disk.py`'s bursts timed in two halves) and reading them. So here:

- `Advisor`: one daemon thread queues each gather's reads (`posix_fadvise(WILLNEED)`, which releases
  the GIL), the rows its codes estimate best first, and counts them off in the gather's `Ticket`
  as it goes: the rows a spent wait leaves unread are the least likely to matter;
- `read_cached`: the query's thread copies the rows already advised whose pages have landed with
  `pread(RWF_NOWAIT)`, which fails at once (EAGAIN) on a page still being read instead of waiting
  (~2 us a row), and looks again every lake/ann.py COLD_POLL_S until its wait budget is spent
  (`query_wait`: spent only while the disk stands still, no read queued and no row landed, so a
  slow disk is waited for and a stalled one is not). Only advised rows are tried: a NOWAIT read of
  a page not in the cache at all would itself submit its read.

A row still unread when the budget is spent is ranked by its codes' estimate (lake/ann.py
`Segment._gather`); what its ticket had not queued yet is dropped (`Ticket.cancelled`), and the next
gather that needs the row asks for it again. numpy only."""

from __future__ import annotations

import errno
import os
import queue
import threading
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from lake.vectors import file_start


@dataclass
class Spots:
    """Some of a gather's rows that lie in one part of its array: their places in the gather
    (`where`), the part, and where the part's row 0 lies in its file (None: not a file map)."""

    where: np.ndarray
    rows: np.ndarray  # row numbers within the part
    part: Any
    start: Optional[tuple[str, int]]

    @property
    def width(self) -> int:
        return int(self.part.shape[1]) * self.part.dtype.itemsize


def _locate(array, rows: np.ndarray) -> tuple[list, np.ndarray, np.ndarray]:
    """(the parts of `array`, a view of a np.memmap or a MappedRows; the part each of `rows` lies in;
    its row number within that part)."""
    parts = getattr(array, "parts", None)
    if parts is None:
        return [array], np.zeros(len(rows), np.int64), rows
    which = np.searchsorted(array.starts, rows, side="right") - 1
    return parts, which, rows - array.starts[which]


def spots(array, rows: np.ndarray, where: np.ndarray) -> list[Spots]:
    """The rows `rows[where]` of `array` (a view of a np.memmap, or a MappedRows) by the part they
    lie in, in the order of `where` (ascending rows: the parts in order)."""
    parts, which, local = _locate(array, rows[where])
    out = []
    for j in np.unique(which).tolist():
        mine = which == j
        out.append(Spots(where[mine], local[mine], parts[j], file_start(parts[j])))
    return out


@dataclass
class Ticket:
    """A gather's fresh rows handed to the `Advisor`, in the order their reads are queued (the best
    estimated first: when the wait is spent, the rows left are the least likely to matter): `done`
    of them have been queued so far."""

    where: np.ndarray  # the rows' places in the gather, in that order
    reads: list[tuple[Optional[str], int, int]]  # (file or None: in this process, offset, bytes) each
    done: int = 0
    cancelled: bool = False  # its gather stopped waiting: the reads not queued yet are dropped, so
    # the next gathers' tickets do not queue behind them (a later gather asks again for what it needs)

    def ready(self, size: int) -> np.ndarray:
        """A mask over the gather's `size` rows: those whose reads are queued."""
        mask = np.zeros(size, bool)
        mask[self.where[: self.done]] = True
        return mask


def ticket(array, rows: np.ndarray, where: np.ndarray) -> Ticket:
    """The reads of rows `rows[where]` of `array` (a view of a np.memmap, or a MappedRows), in the
    order of `where`."""
    parts, which, local = _locate(array, rows[where])
    starts = {j: file_start(parts[j]) for j in np.unique(which).tolist()}
    reads = []
    for j, row in zip(which.tolist(), local.tolist()):
        width = int(parts[j].shape[1]) * parts[j].dtype.itemsize
        start = starts[j]
        reads.append((None, 0, 0) if start is None else (start[0], start[1] + row * width, width))
    return Ticket(np.asarray(where), reads)


class Advisor:
    """One daemon thread that queues the reads of gathers' rows (posix_fadvise WILLNEED), the
    tickets in the order given. It starts with the first ticket and then waits for the next."""

    def __init__(self):
        self._jobs: queue.SimpleQueue[Ticket] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._thread: Optional[threading.Thread] = None

    def advise(self, array, rows: np.ndarray, where: np.ndarray) -> Ticket:
        """Queue the reads of rows `rows[where]` of `array`, in the order of `where`."""
        job = ticket(array, rows, where)
        self._jobs.put(job)
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="rtcache-advisor", daemon=True)
                self._thread.start()
        return job

    def _run(self) -> None:
        while True:
            _advise(self._jobs.get())


def _advise(job: Ticket) -> None:
    fds: dict[str, int] = {}
    try:
        for path, offset, width in job.reads:
            if job.cancelled:
                return
            if path is not None:
                try:
                    fd = fds.get(path)
                    if fd is None:
                        fd = fds[path] = os.open(path, os.O_RDONLY)
                    os.posix_fadvise(fd, offset, width, os.POSIX_FADV_WILLNEED)
                except OSError:
                    pass  # a file that cannot be opened: its rows then wait as the map's reads would
            job.done += 1
    finally:
        for fd in fds.values():
            os.close(fd)


ADVISOR = Advisor()  # the process's: its thread idles on an empty queue


def read_cached(array, rows: np.ndarray, out: np.ndarray, asked: np.ndarray) -> np.ndarray:
    """Of the rows `rows[i]` of `array` with `asked[i]`, those whose bytes are all in the page cache
    copied into `out[i]` without waiting on the disk (pread RWF_NOWAIT; a read that would wait fails
    at once, or returns short); returns the mask of the rows read. Rows of an array that is not a
    file map, or on a kernel or file system without RWF_NOWAIT, are read the ordinary way (waiting)."""
    read = np.zeros(len(rows), bool)
    for s in spots(array, rows, np.flatnonzero(asked)):
        _read(s, out, read)
    return read


def _read(s: Spots, out: np.ndarray, read: np.ndarray) -> None:
    flag = getattr(os, "RWF_NOWAIT", None)
    if s.start is None or flag is None:
        out[s.where], read[s.where] = s.part[s.rows], True
        return
    path, start = s.start
    width = s.width
    fd = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_RANDOM)  # a short read starts no readahead window (8 MB here)
        for i, row in zip(s.where.tolist(), s.rows.tolist()):
            try:
                read[i] = os.preadv(fd, [out[i]], start + row * width, flag) == width  # short: a page not read yet
            except BlockingIOError:
                pass
            except OSError as e:  # no RWF_NOWAIT here: wait for the row
                if e.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                    raise
                out[i], read[i] = s.part[row], True
    finally:
        os.close(fd)
