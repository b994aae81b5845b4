"""A memory's rows read into the page cache in runs (lake/warm.py): the warmer reads exactly the
ranges it is given, each once, a segment searched goes before the rest, and a memory hands it its
segments at its first query only when its vectors fit in RAM. The page cache is observed with
`preadv(RWF_NOWAIT)`, which fails with EAGAIN on a page that is not cached."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # bench/_lake.py: the synthetic lake writer

MB = 1 << 20


def _cached(path: Path, offset: int) -> bool:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.preadv(fd, [bytearray(4096)], offset, os.RWF_NOWAIT)
        return True
    except BlockingIOError:
        return False
    finally:
        os.close(fd)


def _resident(m: np.memmap, offset: int) -> bool:
    """Whether the page at `offset` of the file mapped by `m` is in the page cache: mincore(2), which
    reads nothing (a missed `preadv(RWF_NOWAIT)` may start the readahead of a window around it)."""
    import ctypes
    import mmap

    libc = ctypes.CDLL(None, use_errno=True)
    base = m.__array_interface__["data"][0]
    page = base + offset // mmap.PAGESIZE * mmap.PAGESIZE
    vec = (ctypes.c_ubyte * 1)()
    if libc.mincore(ctypes.c_void_p(page), ctypes.c_size_t(mmap.PAGESIZE), vec):
        raise OSError(ctypes.get_errno(), "mincore")
    return bool(vec[0] & 1)


def _advised_random(array) -> bool:
    """Whether the map under `array` (a np.memmap view, or a MappedRows's first part) is advised
    MADV_RANDOM: its mapping's VmFlags in /proc/self/smaps carry "rr"."""
    part = getattr(array, "parts", [array])[0]
    base = np.asarray(part).__array_interface__["data"][0]
    inside = False
    for line in Path("/proc/self/smaps").read_text().splitlines():
        head = line.split()[0]
        if "-" in head and ":" not in head:
            lo, hi = (int(x, 16) for x in head.split("-"))
            inside = lo <= base < hi
        elif inside and line.startswith("VmFlags:"):
            return "rr" in line.split()[1:]
    raise AssertionError("no mapping holds the array")


def _evict(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


@pytest.fixture
def cold_file(tmp_path):
    path = tmp_path / "rows.bin"
    path.write_bytes(np.random.default_rng(0).integers(0, 255, 24 * MB, dtype=np.uint8).tobytes())
    _evict(path)
    if _cached(path, 12 * MB):
        pytest.skip("this filesystem keeps the file's pages in memory (tmpfs): nothing to observe")
    return path


def test_a_warmer_reads_the_ranges_it_is_given_each_once_and_nothing_else(cold_file):
    from lake.vectors import Run
    from lake.warm import Warmer

    dim = 512  # 1 KB a float16 row
    warmer = Warmer(cold_file.parent, chunk=MB)
    run = Run(cold_file.name, 4 * MB, 8 * 1024)  # 8 MB from 4 MB: eight chunks
    queued = time.monotonic()
    warmer.add([run], dim)
    assert warmer.wait(30)
    assert warmer.bytes_read == 8 * MB
    assert warmer.finished and queued <= warmer.finished_at <= time.monotonic()  # when it ran empty
    assert all(_cached(cold_file, off) for off in range(4 * MB, 12 * MB, 256 * 1024))
    assert not _cached(cold_file, 20 * MB)  # outside the run: not read
    warmer.add([run], dim)  # again: skipped
    warmer.add([Run("missing.bin", 0, 10)], dim)  # a file that cannot be opened: skipped, no error
    assert warmer.wait(30) and warmer.bytes_read == 8 * MB


def test_runs_queued_first_go_before_those_still_waiting():
    import threading

    from lake.vectors import Run
    from lake.warm import Warmer

    warmer, order, started, release = Warmer(Path("."), chunk=MB), [], threading.Event(), threading.Event()

    def read(path, offset, length):
        order.append(path)
        started.set()
        release.wait(30)

    warmer._read_range = read
    warmer.add([Run(name, 0, 1) for name in "abcd"], 512)
    assert started.wait(30)  # "a" is being read; b, c, d wait
    warmer.add([Run("d", 0, 1), Run("e", 0, 1), Run("a", 0, 1)], 512, first=True)  # "a": read already
    release.set()
    assert warmer.wait(30)
    assert order == ["a", "d", "e", "b", "c"]


def test_a_prefetch_queues_the_reads_of_exactly_the_rows_asked_for(cold_file):
    import time

    from lake.vectors import MappedRows, prefetch

    dim, rows = 1024, np.array([3, 700, 2500, 5000])  # 2 KB rows: 12 MB in two maps of 6 MB
    m = np.memmap(cold_file, np.uint8, mode="r")
    parts = [m[o : o + 6 * MB].view(np.float16).reshape(-1, dim) for o in (2 * MB, 12 * MB)]
    both = MappedRows(parts, dim)
    assert prefetch(both, rows) == len(rows)
    spots = [2 * MB + int(r) * 2048 if r < 3072 else 12 * MB + (int(r) - 3072) * 2048 for r in rows]
    deadline = time.monotonic() + 10
    while not all(_resident(m, off) for off in spots) and time.monotonic() < deadline:
        time.sleep(0.01)  # the advice queues the reads: they land a moment later
    assert all(_resident(m, off) for off in spots)
    assert not _resident(m, 2 * MB + 1500 * 2048) and not _resident(m, 20 * MB)  # no other row
    assert prefetch(np.zeros((4, dim), np.float16), rows[:2]) == 0  # not a file map: nothing to advise


def test_the_warmer_reads_under_the_idle_cpu_and_io_classes():
    import threading

    import psutil

    from lake.vectors import Run
    from lake.warm import Warmer

    if not hasattr(os, "SCHED_IDLE"):
        pytest.skip("no SCHED_IDLE on this platform")
    warmer, seen = Warmer(Path("."), chunk=MB), []

    def read(path, offset, length):
        tid = threading.get_native_id()
        seen.append((os.sched_getscheduler(tid), psutil.Process(tid).ionice().ioclass))

    warmer._read_range = read
    warmer.add([Run("a", 0, 1)], 512)
    assert warmer.wait(30)
    assert seen == [(os.SCHED_IDLE, psutil.IOPRIO_CLASS_IDLE)]
    assert os.sched_getscheduler(threading.get_native_id()) != os.SCHED_IDLE  # the caller's own class untouched


def test_a_memory_warms_its_segments_from_its_first_query_only_when_they_fit_in_ram(tmp_path, prefect_harness, monkeypatch):
    import runtime.memory as memory_module
    from bench._lake import ENCODER, commit_synthetic_lake
    from flows.index import index_flow
    from lake.vectors import read_runs
    from runtime.memory import Memory

    rng = np.random.default_rng(5)
    big, other = (rng.normal(0, 1, (rows, 96)) for rows in (5000, 3000))
    big, other = ((v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32) for v in (big, other))
    root = tmp_path / "root"
    commit_synthetic_lake(str(root), [("big", big), ("other", other)], seed=5)
    index_flow(root=str(root), encoder=ENCODER, sample_size=300, seed=0)
    lake = root / "lake"
    ann = Memory.open(str(root), ENCODER)._ann.datasets
    runs = [run for ds in ("big", "other") for rec in ann[ds]["front"] for run in read_runs(lake / rec["runs"])[0]]
    for path in {run.path for run in runs}:
        _evict(lake / path)
    if _cached(lake / runs[0].path, runs[0].offset):
        pytest.skip("this filesystem keeps the file's pages in memory (tmpfs): nothing to observe")

    import threading

    import lake.ann as ann_module
    from lake.warm import Warmer

    prefetched, release = [], threading.Event()
    real_prefetch, real_read = ann_module.prefetch, Warmer._read_range
    monkeypatch.setattr(ann_module, "prefetch", lambda array, rows: prefetched.append(len(rows)) or real_prefetch(array, rows))
    monkeypatch.setattr(Warmer, "_read_range", lambda self, *item: release.wait(30) and real_read(self, *item))
    mem = Memory.open(str(root), ENCODER)
    assert mem.warmer is None  # opened: nothing queued before the first query
    mem.search(big[0], k=10, m=1, mode="filtered", camera="front")  # routed to "big" only
    assert sum(prefetched) > 0 and mem.warmer is not None  # not warmed yet: the query's own rows queued together
    prefetched.clear()
    mem.search(big[0], k=10, m=1, mode="filtered", camera="front")
    assert sum(prefetched) == 0  # the same rows again: gathered before, in the page cache since
    release.set()
    assert mem.warmer.wait(30)
    prefetched.clear()
    mem.search(big[1], k=10, m=1, mode="filtered", camera="front")
    assert not prefetched  # the warmer has read everything: gathers read the page cache directly
    segments = mem._all_segments()
    assert _advised_random(segments[("big", "front")][0].vectors)  # searched or not: a fault reads its own page
    mem.search(big[0], k=10, mode="exact", camera="front")  # a scan advises its range sequential, then back
    assert _advised_random(segments[("big", "front")][0].vectors)
    assert _advised_random(segments[("other", "front")][0].vectors)
    assert mem.warmer.bytes_read == sum(run.rows for run in runs) * 96 * 2  # both segments, each once
    assert all(_cached(lake / run.path, run.offset + run.rows * 96 * 2 - 4096) for run in runs)

    off = Memory.open(str(root), ENCODER)
    off.warm_segments = False
    off.search(big[0], k=10, m=1, mode="filtered", camera="front")
    assert off.warmer is None
    assert not _advised_random(off._all_segments()[("other", "front")][0].vectors)  # not warmed: readahead
    monkeypatch.setattr(memory_module, "random_reads", lambda _bytes: True)  # a memory larger than RAM
    large = Memory.open(str(root), ENCODER)
    prefetched.clear()
    large.search(big[0], k=10, m=1, mode="filtered", camera="front")
    assert large.warmer is None and _advised_random(large._all_segments()[("big", "front")][0].vectors)
    assert sum(prefetched) > 0  # no warmer, ever: a gather's fresh rows are queued together for good
    prefetched.clear()
    large.search(big[0], k=10, m=1, mode="filtered", camera="front")
    assert sum(prefetched) == 0  # rows gathered before: no call
    large.search(big[2], k=10, m=1, mode="filtered", camera="front")
    assert sum(prefetched) > 0  # another query's rows, not gathered before
    large.search(big[0], k=10, mode="exact", camera="front")
    assert _advised_random(large._all_segments()[("big", "front")][0].vectors)


def test_a_read_that_must_not_wait_takes_the_cached_rows_and_leaves_the_others(cold_file):
    """lake/cold.py `read_cached`: RWF_NOWAIT reads copy the rows whose pages are cached and leave
    the others unread; once they are read, a second call fills them, row for row as the map."""
    from lake.cold import read_cached
    from lake.vectors import MappedRows

    dim, rows = 1024, np.array([3, 700, 2500, 5000])  # 2 KB rows: 12 MB in two maps of 6 MB
    m = np.memmap(cold_file, np.uint8, mode="r")
    parts = [m[o : o + 6 * MB].view(np.float16).reshape(-1, dim) for o in (2 * MB, 12 * MB)]
    both = MappedRows(parts, dim)
    fd = os.open(cold_file, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_RANDOM)  # no readahead: only the two rows' pages
        for off in (2 * MB + 3 * 2048, 12 * MB + (5000 - 3072) * 2048):
            os.pread(fd, 2048, off)
    finally:
        os.close(fd)
    out = np.zeros((4, dim), np.float16)
    read = read_cached(both, rows, out, np.ones(4, bool))
    assert read.tolist()[:2] == [True, False] and read[3]  # row 2500's page was never read either
    want = np.asarray(both[rows]).view(np.uint16)  # every row read now, waiting (as bits: random bytes hold NaNs)
    assert np.array_equal(out.view(np.uint16)[read], want[read]) and not out[1].any()
    assert read_cached(both, rows, out, ~read).tolist() == (~read).tolist()  # only the rows asked
    assert np.array_equal(out.view(np.uint16), want)


def _cold_segment(rows: np.ndarray):
    """A segment over in-process rows that gathers as a cold one does (its rows tracked, fresh ones
    read by lake/cold.py)."""
    from lake.ann import AnnParams, Segment

    built = Segment.in_memory(
        rows, [f"e{i // 30}" for i in range(len(rows))], np.arange(len(rows)) % 30, AnnParams(min_rows=1000)
    )
    return Segment(built.vectors, built.params, ids=built._ids, index=built.index, cold=True)


def _unit(x):
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_a_cold_query_whose_wait_is_spent_ranks_its_unread_rows_by_their_codes(monkeypatch):
    """With a wait budget (lake/ann.py `query_wait`), a gather's fresh rows that the disk has not
    read when it is spent (here: a disk that never reads two chosen rows) are scored by their codes' estimates, less
    the over-estimate the rows read show; the rest exactly. The late rows are counted and asked for
    again: the same query afterwards, rows all read, answers as a segment that never waited."""
    import lake.ann as ann_module
    from lake.ann import _scores, query_wait
    from lake.cold import read_cached

    rng = np.random.default_rng(4)
    centres = rng.normal(0, 1, (12, 128))
    rows = _unit(centres[rng.integers(0, 12, 6000)] + rng.normal(0, 0.8, (6000, 128)))
    q = _unit((rows[17] + rng.normal(0, 0.2, 128))[None])[0]
    patient = _cold_segment(rows)
    want_scores, want_rows = patient.search(q, 20)
    slow = set(want_rows[np.argsort(-want_scores)][:2].tolist())  # the true best two: the disk has not read them

    def disk(array, rows, out, asked):
        return read_cached(array, rows, out, asked & ~np.isin(rows, list(slow)))

    monkeypatch.setattr(ann_module, "read_cached", disk)
    seg = _cold_segment(rows)
    advised, advise = [], ann_module.ADVISOR.advise
    monkeypatch.setattr(
        ann_module.ADVISOR, "advise", lambda array, asked, where: advised.append((asked, where)) or advise(array, asked, where)
    )
    with query_wait(0.002) as budget:
        scores, found = seg.search(q, 20)
    asked, where = advised[-1]
    keys, estimates = seg._candidates(q, seg.params.rescored(len(rows), 20), seg.nprobe)
    by_row = dict(zip(keys.tolist(), estimates.tolist()))
    queued = [by_row[r] for r in asked[where].tolist()]
    assert len(queued) == len(keys) and queued == sorted(queued, reverse=True)  # best estimated first
    assert budget.late_rows == 2 and slow <= set(found.tolist())  # ranked by estimates, they still make the top 20
    assert budget.wait_s == 0.0  # spent waiting for them
    exact = dict(zip(found.tolist(), _scores(np.asarray(seg.vectors)[found], q).tolist()))
    for row, score in zip(found.tolist(), scores.tolist()):
        if row in slow:
            assert score != exact[row] and abs(score - exact[row]) < 0.1
        else:
            assert score == exact[row]
    assert not seg._touched[list(slow)].any()  # queued, not read: the next gather asks again
    monkeypatch.setattr(ann_module, "read_cached", read_cached)
    with query_wait(0.002) as budget:
        again = seg.search(q, 20)
    assert budget.late_rows == 0 and np.array_equal(again[1], want_rows) and np.array_equal(again[0], want_scores)
    assert 0.0 < budget.wait_s <= 0.002  # read at the first look: next to nothing spent
    assert seg._touched[list(slow)].all()


def _moving_disk(rate: float, stall_after: int | None = None):
    """A disk that lands `rate` of the rows asked a second from its first look, and none after the
    `stall_after`th (a stall)."""
    from lake.cold import read_cached

    state = {"t0": None, "landed": 0}

    def disk(array, rows, out, asked):
        now = time.monotonic()
        state["t0"] = now if state["t0"] is None else state["t0"]
        allowed = int((now - state["t0"]) * rate) if stall_after is None else min(int((now - state["t0"]) * rate), stall_after)
        mask = np.zeros(len(rows), bool)
        mask[np.flatnonzero(asked)[: max(0, allowed - state["landed"])]] = True
        got = read_cached(array, rows, out, mask)
        state["landed"] += int(got.sum())
        return got

    return disk, state


@pytest.mark.parametrize("case", ["moving", "stalled", "capped"])
def test_a_cold_wait_is_spent_only_while_the_disk_does_not_move(monkeypatch, case):
    """A query's wait budget is spent by a disk standing still (no read queued, no row landed), not
    by a slow one: rows landing steadily are all waited for, however long past the budget (up to its
    cap in all); when they stop landing, the rest are late once the budget passes."""
    import lake.ann as ann_module
    from lake.ann import COLD_CAP_S, query_wait

    rng = np.random.default_rng(8)
    rows = _unit(rng.normal(0, 1, (12, 96))[rng.integers(0, 12, 6000)] + rng.normal(0, 0.8, (6000, 96)))
    q = _unit((rows[23] + rng.normal(0, 0.2, 96))[None])[0]
    want = _cold_segment(rows).search(q, 20)
    rate, stall_after = {"moving": (4_000, None), "stalled": (10_000, 50), "capped": (2_000, None)}[case]
    disk, state = _moving_disk(rate, stall_after)
    monkeypatch.setattr(ann_module, "read_cached", disk)
    seg = _cold_segment(rows)
    started = time.monotonic()
    with query_wait(0.02) as budget:  # (wider than a poll: the advisor's thread may wait for a core)
        if case == "capped":
            budget.cap_s = 0.04
        got = seg.search(q, 20)
    waited = time.monotonic() - started
    asked = seg.params.rescored(len(rows), 20)
    if case == "moving":  # 4 rows a ms: the gather waits for all 320, far past its 20 ms
        assert budget.late_rows == 0 and state["landed"] == asked and waited > 0.05
        assert budget.wait_s == 0.02 and budget.cap_s < COLD_CAP_S  # no still spell: none of the budget spent
        assert np.array_equal(got[1], want[1]) and np.array_equal(got[0], want[0])
    elif case == "stalled":
        assert state["landed"] == 50 and budget.late_rows == asked - 50 and budget.wait_s == 0.0
        assert waited < 0.25  # not the cap's wait
    else:  # still moving at the cap: the rest late, the stall budget untouched
        assert 0 < state["landed"] < asked and budget.late_rows == asked - state["landed"] and budget.cap_s == 0.0
        assert budget.wait_s > 0.0


def test_a_memory_with_a_cold_wait_reports_its_late_rows(monkeypatch):
    import lake.ann as ann_module
    from runtime.memory import Block, Memory

    rng = np.random.default_rng(5)
    rows = _unit(rng.normal(0, 1, (3000, 64)))
    mem = Memory.from_blocks(
        "synthetic", [Block("a", "front", [f"e{i // 30}" for i in range(3000)], np.arange(3000) % 30, rows)], []
    )
    _, timing = mem.search(rows[9], k=10, m=1, mode="filtered", camera="front")
    assert "late_rows" not in timing  # no wait budget: a query waits for the disk
    for seg in mem._all_segments()[("a", "front")]:
        seg._touched = np.zeros(len(seg), bool)  # as a memory whose warmer has not finished
    monkeypatch.setattr(ann_module, "read_cached", lambda array, rows, out, asked: np.zeros(len(rows), bool))  # reads nothing
    mem.cold_wait_ms = 1.0
    got, timing = mem.search(rows[9], k=10, m=1, mode="filtered", camera="front")
    assert timing["late_rows"] >= 10 and len(got) == 10
    _, timing = mem.search(rows[9], k=10, m=1, mode="filtered", camera="front")
    assert timing["late_rows"] >= 10  # still unread: asked again, late again


def test_a_cold_segment_with_a_wait_budget_reads_its_rows_from_disk_off_its_thread(tmp_path):
    """The real path of lake/cold.py: a segment mapped over an evicted file, searched with a wait
    budget. With time to wait, its rows' reads are queued by the advisor's thread and taken as they
    land: the same answer as the rows in this process, no row late, the rows' pages cached after;
    with none, the rows not landed at the first look are late, and asked for again by the next
    search, which then answers exactly."""
    from lake.ann import COLD_CAP_S, AnnParams, Segment, query_wait
    from lake.cold import read_cached

    rng = np.random.default_rng(6)
    dim, n = 256, 8192
    rows = _unit(rng.normal(0, 1, (24, dim))[rng.integers(0, 24, n)] + rng.normal(0, 0.7, (n, dim))).astype(np.float16)
    path = tmp_path / "rows.f16"
    path.write_bytes(rows.tobytes())
    _evict(path)
    if _cached(path, n * dim):
        pytest.skip("this filesystem keeps the file's pages in memory (tmpfs): nothing to observe")
    built = Segment.in_memory(rows, [f"e{i // 30}" for i in range(n)], np.arange(n) % 30, AnnParams(min_rows=1000))
    want = built.search(rows[11].astype(np.float32), 20)

    def mapped():
        view = np.memmap(path, np.float16, mode="r").reshape(n, dim)
        return Segment(view, built.params, ids=built._ids, index=built.index, cold=True), view

    seg, view = mapped()
    with query_wait(5.0) as budget:
        got = seg.search(rows[11].astype(np.float32), 20)
    assert budget.late_rows == 0 and budget.wait_s == 5.0 and budget.cap_s < COLD_CAP_S  # it waited as the rows
    # landed (none of the stall budget spent), and read them all
    assert np.array_equal(got[1], want[1]) and np.allclose(got[0], want[0], atol=1e-6)
    touched = np.flatnonzero(seg._touched)
    assert (
        len(touched) >= 20
        and read_cached(view, touched, np.empty((len(touched), dim), np.float16), np.ones(len(touched), bool)).all()
    )
    _evict(path)
    seg, view = mapped()
    with query_wait(0.0) as budget:
        got = seg.search(rows[11].astype(np.float32), 20)
    assert budget.late_rows > 0 and len(got[1]) == 20
    candidates = seg._candidates(rows[11].astype(np.float32), seg.params.rescored(n, 20), seg.nprobe)[0]
    assert len(np.setdiff1d(candidates, np.flatnonzero(seg._touched))) == budget.late_rows  # asked again next time
    with query_wait(5.0) as budget:
        again = seg.search(rows[11].astype(np.float32), 20)
    assert budget.late_rows == 0 and np.array_equal(again[1], want[1])


def test_a_tickets_reads_are_the_rows_file_offsets_in_the_order_given(cold_file):
    from lake.cold import ticket
    from lake.vectors import MappedRows

    dim = 1024  # 2 KB rows, two maps of 6 MB from 2 MB and 12 MB
    m = np.memmap(cold_file, np.uint8, mode="r")
    both = MappedRows([m[o : o + 6 * MB].view(np.float16).reshape(-1, dim) for o in (2 * MB, 12 * MB)], dim)
    rows, where = np.array([3, 700, 2500, 5000]), np.array([3, 0, 2])
    job = ticket(both, rows, where)
    assert [(str(path), offset, width) for path, offset, width in job.reads] == [
        (str(cold_file), 12 * MB + (5000 - 3072) * 2048, 2048),
        (str(cold_file), 2 * MB + 3 * 2048, 2048),
        (str(cold_file), 2 * MB + 2500 * 2048, 2048),
    ]
    job.done = 2
    assert job.ready(4).tolist() == [True, False, False, True]
    assert ticket(np.zeros((4, dim), np.float16), rows[:2] % 4, np.array([1])).reads == [(None, 0, 0)]  # in this process


def test_a_disk_watch_times_reads_past_the_page_cache_in_its_window(tmp_path):
    """bench/disk.py `DiskWatch`: reads of a file at its pace while it is held, none after; its
    summary counts the reads of a window; the file's pages stay out of the cache (O_DIRECT)."""
    from bench.disk import DiskWatch

    path = tmp_path / "rows.bin"
    path.write_bytes(np.random.default_rng(9).bytes(4 * MB))
    _evict(path)
    with DiskWatch(path, seed=1, gap_s=0.005) as watch:
        time.sleep(0.3)
        middle = time.monotonic()
        time.sleep(0.1)
    if not watch.reads:
        pytest.skip("this filesystem refuses O_DIRECT (tmpfs): nothing to time")
    count = len(watch.reads)
    time.sleep(0.05)
    assert len(watch.reads) == count >= 10  # it stopped with the context
    whole, late = watch.summary(), watch.summary(since=middle)
    assert whole["reads"] == count and 0 < late["reads"] < count and whole["max_ms"] >= whole["p50_ms"] > 0
    assert whole["over_20ms"] == sum(ms > 20 for _, ms in watch.reads)
    assert not _cached(path, 2 * MB)
