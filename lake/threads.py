"""The thread pools a search shares its cores with: a BLAS with worker threads of its own (numpy's
OpenBLAS, a pthreads build) runs on one thread while a memory decides or searches, so that faiss's
OpenMP threads (the fast-scan search splits one query's lists over them, lake/ann.py) and torch's
pool have the cores to themselves.

Why: OpenBLAS's worker threads spin for ~0.1 s after every multi-threaded call. Measured on 2 cores:
beside torch's OpenMP pool they made the embedding after each retrieval ~8x slower (12 -> 100 ms a
tiny-model frame); beside faiss's two search threads the 3M bench's warm filtered p50 went 4.1 ->
7.8 ms (one BLAS thread: back to ~4 ms). The searches' mat-vecs (a few hundred rows) are
memory-bound, so one BLAS thread costs them ~0.05 ms a query.

A BLAS threaded by OpenMP (faiss's bundled OpenBLAS) is left alone: its thread count is the calling
thread's OpenMP count, so limiting it (as this did until 2026-12-18) put faiss's own search on one
thread too, and the split of a query's lists never ran inside a memory's search. Measured in the 3M
bench's query mix (A/B in one process, three rounds): warm p50 3.09-3.21 ms limiting both, 2.63-2.69
ms limiting numpy's only; p90 4.8 -> 3.6 ms. It has no workers of its own to spin.

threadpoolctl sets the limit; the outermost holder in a thread sets it and restores the count found
when it leaves (nested holders, as a memory's search inside a decision, cost a counter). numpy's
OpenBLAS count is process-wide (a limit set in one thread is seen in another), so holders in several
threads at once can restore out of order: a search may then run beside two BLAS threads, and the
count may be left at one after all have left. Speed only, never results; a process-wide holder
count is the fix, not made (a first version of one failed its own cross-thread test, cause not
found)."""

from __future__ import annotations

import functools
import sys
import threading
from contextlib import contextmanager

_DEPTH = threading.local()
OPENMP = "openmp"  # threadpoolctl's threading layer of a BLAS whose threads are OpenMP's (left alone)


def _controller():
    """threadpoolctl's view of the BLAS libraries to limit, made again only when a module was
    imported since the last one (finding them costs ~2 ms): a BLAS loaded after the first search is
    then seen too. A view made once missed one, and a test that counts the BLAS threads failed when
    run after the ANN tests."""
    return _controller_for(len(sys.modules))


@functools.lru_cache(maxsize=1)
def _controller_for(modules: int):
    from threadpoolctl import ThreadpoolController

    found = ThreadpoolController()
    layers = {getattr(lib, "threading_layer", None) for lib in found.lib_controllers if lib.user_api == "blas"}
    return found.select(threading_layer=list(layers - {OPENMP}))


@contextmanager
def one_blas_thread():
    """numpy's BLAS on one thread while this thread holds the context."""
    depth = getattr(_DEPTH, "n", 0)
    _DEPTH.n = depth + 1
    try:
        if depth:
            yield
            return
        with _controller().limit(limits=1, user_api="blas"):
            yield
    finally:
        _DEPTH.n = depth


@contextmanager
def omp_threads(n: int):
    """faiss's OpenMP thread count set to `n` for the calling thread while it holds the context, and
    restored after (libgomp keeps the count per thread: other threads' searches and builds keep
    theirs). A memory's query scans on one thread unless its previous query ended just before
    (lake/ann.py `query_threads`): a second OpenMP thread halves a scan only while it is awake. After
    an idle gap the split woke a sleeping thread, and on these
    machines that cost ~10 ms: 3M lake, warm, 60 queries with a pause before each, p50 of the
    filtered k-NN with two threads / one: 2.78-3.07 / 3.02-3.19 ms back to back, 3.28-3.57 / 3.43-3.76
    ms after 10 ms, 4.44-5.60 / 3.66-3.91 ms after 30 ms (p90 15 / 5.1-5.3), 15.0-15.1 / 3.84-4.62 ms
    after 100 ms, a robot's 10 Hz."""
    import faiss

    before = faiss.omp_get_max_threads()
    if before == n:
        yield
        return
    faiss.omp_set_num_threads(n)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)
