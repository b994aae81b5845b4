"""Retrieval on the lake's real path: a synthetic lake shaped like the real memory (datasets of very
unequal sizes, tight and diverse, each a mixture of clusters, episodes of 30 temporally correlated
frames, 2176-d float16 unit vectors, the real schemas with steps and episodes rows), indexed by the
real index stage (`index_flow`: centroids, samples, sub-centroids, one ANN segment per block), then
opened by a fresh process that measures what a controller that restarts waits for.

    .venv/bin/python bench/retrieval.py [--sizes 100000,1000000,3000000] [--datasets 20] [--queries 200]
                                        [--recall-queries 50] [--sample-size 5000] [--m 3] [--keep DIR] [--json]
                                        [--evict] [--settle-max-s 300] [--no-reindex] [--no-warm]
                                        [--cold-wait-ms MS] [--spectrum clusters|powerlaw]

Printed per size, all measured in one run: build (lake write, index stage) and disk (in all, the
embeddings, the ANN files, the samples: the local index and its sidecars, a fixed cost per dataset
and camera, and bytes a frame with and without them); in the fresh
process: open time, open + first filtered query, p50/p99 of the filtered index query (first pass:
each query's pages mapped on first touch; warm: the same queries again, once the warmer below has
read the memory: the steady state a controller serves in; paced: the first 50 of them
warm again with 0.1 s before each, a robot's 10 Hz, where an idle core must wake; unprobed: warm again
with every routed segment searched in full, so `probe_gain_warm` is the skip's gain) and of a whole
search call (routing, k-NN, N=3 snippets from the lake; embedding excluded), hierarchical p50,
recall@10/@50 of filtered and hierarchical against exact (a float16 scan of everything), routing
accuracy (the query's own dataset in the top m) per router, and the process's peak RSS while
serving (before exact mode; split into heap `rss_anon` and mapped file pages `rss_file`) and after
exact mode (which maps every vector into the process). Queries are
held-out frames drawn like the memory (a dataset chosen in proportion to its size). A memory that
fits in RAM reads its segments' rows into the page cache in the background from its first query,
the ones searched first (lake/warm.py): `warmed_gb_first_pass` is what it had read by the end of the
first pass, `warmed_s_after_first_query` when it had read all; `--no-warm` serves without.
With `--evict` the lake is first left to settle (`settle`: a lake just written stalls a cold query's
reads for up to a minute while the disk absorbs it): `disk_settle_s` is the wait, and
`disk_burst_max_ms_first` / `_last` the slowest probe burst before and after it.
`memory_read_gb_s_before_warm` / `_after_whole`: one thread's memory read speed at those moments
(`memory_read_gb_s`), the machine's speed the warm figures were measured at; `cpu_steal_ms_first_pass`,
`_after_100` and `_warm`: the vCPU time the hypervisor took during those queries (/proc/stat), a
tail's other cause beside the disk; `disk_watch_*_first_pass` and `_after_100`: the device's own
latency meanwhile (bench/disk.py `DiskWatch`: 4 KB O_DIRECT reads of the largest embeddings file,
50 a second; their count, p50, max and how many took over 20 ms), so a run says whether its disk
stalled. `--cold-wait-ms MS` serves with the memory's `cold_wait_ms` (a
query waits for rows the disk has not read until the disk has stood still MS, or 500 ms in all, and
ranks those left by their codes' estimates: lake/ann.py `query_wait`): `late_rows_first_pass`, `late_queries_first_pass` and
`late_rows_after_100` count them, and the recall figures (measured on the first pass's first
queries, the coldest) include their effect; `filtered_recall_at_50_warm` is the same queries' recall
in the warm pass, where no row is left to the disk."""

from __future__ import annotations

import argparse
import atexit
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DIM = 2176
PACED_QUERIES, PACED_GAP_S = 50, 0.1  # the paced warm pass: 10 Hz, a robot's decision rate


SPECTRA = ("clusters", "powerlaw")


class Spectrum:
    """What the synthetic vectors assume about real embeddings' covariance.

    - `clusters` (the default, and the harder one for compression): every dimension has the same
      variance: datasets, clusters, episodes and the within-episode walk are isotropic Gaussians, so
      a query's top 50 among one cluster's frames is decided by noise spread over all 2176 dims
      (PCA to 256 dims keeps half of it; bench/ann.py).
    - `powerlaw`: the same structure drawn with per-dimension scales sd_i ~ i^(-alpha/2) (eigenvalues
      ~ i^-alpha, alpha 1: what ViT features' spectra look like, a few hundred directions holding
      most variance), then turned by a seeded block-orthogonal rotation (17 blocks of 128 after a
      permutation) so no axis is special."""

    def __init__(self, kind: str = "clusters", seed: int = 0, alpha: float = 1.0):
        if kind not in SPECTRA:
            raise SystemExit(f"unknown spectrum {kind!r} ({', '.join(SPECTRA)})")
        self.kind = kind
        self.sd = np.ones(DIM, np.float32)
        self.rotation = None
        if kind == "powerlaw":
            sd = np.arange(1, DIM + 1, dtype=np.float64) ** (-alpha / 2)
            self.sd = (sd / np.sqrt(np.mean(sd**2))).astype(np.float32)
            rng = np.random.default_rng(10_000 + seed)
            blocks = [np.linalg.qr(rng.normal(size=(128, 128)))[0].astype(np.float32) for _ in range(DIM // 128)]
            self.rotation = (rng.permutation(DIM), blocks)

    def draw(self, rng, shape) -> np.ndarray:
        return rng.normal(0, 1, shape).astype(np.float32) * self.sd

    def turn(self, x: np.ndarray) -> np.ndarray:
        if self.rotation is None:
            return x
        perm, blocks = self.rotation
        x = x[:, perm]
        return np.concatenate([x[:, i * 128 : (i + 1) * 128] @ b for i, b in enumerate(blocks)], axis=1)


def synth(n: int, n_datasets: int, seed: int, spectrum: Spectrum | None = None):
    """[(name, frames, cluster centres)] of datasets summing to ~n frames, and the generator to draw
    their frames from (call `frames` in list order)."""
    spectrum = spectrum or Spectrum()
    rng = np.random.default_rng(seed)
    sizes = np.exp(rng.uniform(np.log(1000), np.log(100_000), n_datasets))
    sizes = np.maximum(200, (sizes / sizes.sum() * n).astype(int))
    datasets = []
    for d, size in enumerate(sizes):
        center = spectrum.draw(rng, DIM)
        k = int(rng.integers(5, 40))
        spread = float(rng.uniform(0.3, 2.0))  # tight datasets (one scene) beside diverse ones (many)
        clusters = center + spread * spectrum.draw(rng, (k, DIM))
        datasets.append((f"ds{d:02d}", int(size), clusters))
    return datasets, rng


def frames(rng, clusters, count: int, episode_len: int = 30, spectrum: Spectrum | None = None):
    """Episodes: a random walk around one cluster centre, ~30 correlated frames each."""
    spectrum = spectrum or Spectrum()
    out = np.empty((count, DIM), np.float32)
    i = 0
    while i < count:
        n = min(episode_len, count - i)
        c = clusters[rng.integers(len(clusters))]
        walk = np.cumsum(0.08 * spectrum.draw(rng, (n, DIM)), axis=0)
        out[i : i + n] = c + 0.3 * spectrum.draw(rng, DIM) + walk
        i += n
    out = spectrum.turn(out)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out


class LazyFrames:
    """A dataset's `frames`, drawn as the lake writer slices them (in order, a file at a time), so a
    10M-frame lake never holds a dataset's float32 frames at once (its biggest ~2M: 17 GB). The
    same draws in the same order as `frames`, and the rotation and normalisation are row-wise: the
    same vectors."""

    def __init__(self, rng, clusters, count: int, spectrum: Spectrum, episode_len: int = 30):
        self.shape = (int(count), DIM)
        self._rng, self._clusters, self._spectrum, self._len = rng, clusters, spectrum, episode_len
        self._drawn, self._served, self._pending = 0, 0, np.zeros((0, DIM), np.float32)

    def __getitem__(self, key: slice) -> np.ndarray:
        start, stop = key.start or 0, min(key.stop, self.shape[0])
        if start != self._served:
            raise ValueError("LazyFrames are read in order")
        episodes = [self._pending]
        while self._drawn < stop:
            n = min(self._len, self.shape[0] - self._drawn)
            c = self._clusters[self._rng.integers(len(self._clusters))]
            walk = np.cumsum(0.08 * self._spectrum.draw(self._rng, (n, DIM)), axis=0)
            episodes.append(c + 0.3 * self._spectrum.draw(self._rng, DIM) + walk)
            self._drawn += n
        rows = np.concatenate(episodes)
        out, self._pending, self._served = rows[: stop - start], rows[stop - start :], stop
        out = self._spectrum.turn(out)
        return (out / np.linalg.norm(out, axis=1, keepdims=True)).astype(np.float32)


def proc_status_gb() -> dict[str, float]:
    """This process's memory fields of /proc/self/status (the kB ones), in GB; empty off Linux."""
    try:
        lines = Path("/proc/self/status").read_text().splitlines()
    except OSError:
        return {}
    fields = (line.split() for line in lines)
    return {f[0].rstrip(":"): int(f[1]) / 1e6 for f in fields if len(f) == 3 and f[2] == "kB"}


def memory_split() -> dict[str, float]:
    """The process's resident memory now: heap and other private pages (RssAnon) and mapped file
    pages (RssFile: page cache the kernel may drop and re-read, shared between processes)."""
    status = proc_status_gb()
    return {
        name: round(status[field], 2) for name, field in (("rss_anon", "RssAnon"), ("rss_file", "RssFile")) if field in status
    }


def rss_gb() -> float:
    """This process's peak resident memory (VmHWM). Not getrusage's ru_maxrss: Linux carries the
    parent's peak across fork + exec into it, so a child of the process that built a 1M lake
    reported that builder's 7.1 GB as its own."""
    peak = proc_status_gb().get("VmHWM")
    return peak if peak is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def steal_ms() -> float:
    """The CPU time the hypervisor has taken from this VM's vCPUs since boot (/proc/stat `steal`, all
    CPUs), in ms; 0.0 where there is no such field. A query slow while it rose waited for a vCPU."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0
    except (OSError, ValueError):
        return 0.0


def memory_read_gb_s(mb: int = 64, repeats: int = 9) -> float:
    """How fast one thread reads memory now: the best of `repeats` sums over a `mb` MB array (twice
    this machine's 32 MB L3). A warm query's time is mostly its codes' reads from DRAM (README "Open-X
    scale" (i)), and this machine's speed drifts within the hour, so the bench prints it before the
    warm pass and after the whole search: two runs' warm figures compare only at like speeds. Adds
    at most `mb` MB to the process's peak resident memory."""
    buf = np.ones((mb << 20) // 8, np.float64)
    best = min(_timed(buf.sum) for _ in range(repeats))
    return round(buf.nbytes / best / 1e9, 1)


def _timed(call) -> float:
    t = time.perf_counter()
    call()
    return time.perf_counter() - t


def embedded_version(root: Path):
    """The id of the first version of a synthetic lake kept under `root` (its embeddings), else None."""
    from catalog.versions import list_versions

    if not (root / "lake").exists():
        return None
    versions = list_versions(str(root))
    return versions[0].id if versions else None


def evict(root: Path) -> int:
    """Drop every lake file's pages from the page cache (posix_fadvise DONTNEED: clean pages of files
    this user can open; no root needed), so the serving process reads from disk; returns the bytes.
    Each file is fsynced first: DONTNEED leaves dirty pages, and a lake just written would otherwise
    stay partly cached and be written back while the serving process reads (until 2026-12-23 a fresh
    lake's cold figures were measured so, the served-again ones were not)."""
    total = 0
    for path in (root / "lake").rglob("*"):
        if path.is_file():
            with open(path, "rb") as f:
                os.fsync(f.fileno())
                os.posix_fadvise(f.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)
            total += path.stat().st_size
    return total


PROBE_BURSTS, PROBE_GAP_S = 40, 10.0  # a settle probe: bursts of a cold query's reads, and the wait between probes


def largest_embeddings_file(root: Path) -> Path | None:
    """The lake's largest embeddings file, which the disk probes read (None: the lake has none)."""
    files = sorted((root / "lake" / "data" / "embeddings").rglob("*.parquet"), key=lambda f: f.stat().st_size)
    return files[-1] if files else None


def disk_burst_ms(root: Path, seed: int, bursts: int = PROBE_BURSTS) -> list[float]:
    """What a cold query's gather waits for on this disk now (bench/disk.py `burst_ms`): bursts of a
    3M query's rescored rows, read together from the lake's largest embeddings file."""
    from bench.disk import burst_ms

    path = largest_embeddings_file(root)
    return burst_ms(path, seed, bursts) if path else []


def disk_watch(root: Path, seed: int):
    """A bench/disk.py `DiskWatch` over the lake's largest embeddings file (the lake has none: one
    that records nothing)."""
    from bench.disk import DiskWatch

    return DiskWatch(largest_embeddings_file(root), seed)


def settle(root: Path, max_s: float, seed: int, limit_ms: float = 20.0) -> dict:
    """Wait, up to `max_s` seconds, until the disk serves a cold query's reads without stalling: a
    lake just written (~15 GB at 3M, fsynced) is still being absorbed below this machine. For 20-70 s
    after 10 GB were written and fsynced, bursts like a query's stalled for 70-264 ms on any file
    (bench/disk.py, README "Open-X scale" (l)): a serving process would measure the disk's write-back. Settled: two probes in a row (PROBE_BURSTS bursts each, PROBE_GAP_S apart) whose
    slowest burst is under `limit_ms`. Returns the wait and the first and last probes' slowest bursts."""
    os.sync()
    t0, calm, probes = time.perf_counter(), 0, []
    while True:
        probes.append(max(disk_burst_ms(root, seed + len(probes)), default=0.0))
        calm = calm + 1 if probes[-1] < limit_ms else 0
        if calm >= 2 or time.perf_counter() - t0 >= max_s:
            break
        time.sleep(PROBE_GAP_S)
    return {
        "disk_settle_s": round(time.perf_counter() - t0, 1),
        "disk_settled": calm >= 2,
        "disk_burst_max_ms_first": round(probes[0], 1),
        "disk_burst_max_ms_last": round(probes[-1], 1),
    }


def build_lake(
    root: Path, n: int, datasets: int, seed: int, sample_size: int, spectrum: str = "clusters", reindex: bool = True
) -> dict:
    from bench._lake import ENCODER, commit_synthetic_lake, disk_bytes
    from catalog.versions import current_version
    from flows.index import index_flow
    from flows.server import ensure_api

    kept = embedded_version(root)  # a lake an earlier `--keep` run wrote: indexed again, not rewritten
    write_s = None
    if kept is None:
        shape = Spectrum(spectrum, seed)
        spec, rng = synth(n, datasets, seed, shape)
        t = time.perf_counter()
        commit_synthetic_lake(str(root), ((name, LazyFrames(rng, clusters, size, shape)) for name, size, clusters in spec), seed)
        write_s = round(time.perf_counter() - t, 1)
    index_s = None
    if reindex or kept is None or ENCODER not in current_version(root).artifacts.ann:
        ensure_api()
        t = time.perf_counter()
        index_flow(root=str(root), encoder=ENCODER, sample_size=sample_size, seed=seed, version=kept)
        index_s = time.perf_counter() - t
    frames_n = sum(r.steps for r in current_version(root).datasets.values())
    data = root / "lake" / "data"
    ann, total = disk_bytes(data / "ann"), disk_bytes(root)
    samples = disk_bytes(data / "local_index") + disk_bytes(data / "index_mmap")  # fixed per dataset, not per frame
    return {
        "frames": frames_n,
        "write_lake_s": write_s,
        "index_stage_s": round(index_s, 1) if index_s else None,
        "index_frames_per_s": round(frames_n / index_s) if index_s else None,
        "disk_gb": round(total / 1e9, 2),
        "ann_disk_gb": round(ann / 1e9, 2),
        "embeddings_disk_gb": round(disk_bytes(data / "embeddings") / 1e9, 2),
        "sample_disk_gb": round(samples / 1e9, 2),
        "disk_bytes_per_frame": round(total / frames_n),
        "disk_bytes_per_frame_without_samples": round((total - samples) / frames_n),
    }


def serve(
    root: str,
    n: int,
    datasets: int,
    seed: int,
    queries: int,
    recall_queries: int,
    m: int,
    spectrum: str = "clusters",
    warm: bool = True,
    cold_wait_ms: float | None = None,
) -> dict:
    """The fresh process: open, first query, then the per-query figures."""
    t0 = time.perf_counter()
    from bench._lake import ENCODER
    from runtime.memory import ROUTERS, Memory
    from runtime.records import LakeRecordStore
    from runtime.search import SearchParams, search_vector

    mem = Memory.open(root, ENCODER)
    mem.warm_segments = warm
    mem.cold_wait_ms = cold_wait_ms
    open_s = time.perf_counter() - t0
    samples = [memory_split()]  # heap and mapped file pages at each phase's end: which one peaks
    shape = Spectrum(spectrum, seed)
    spec, _ = synth(n, datasets, seed, shape)
    qrng = np.random.default_rng(seed + 1)
    weights = np.array([s for _, s, _ in spec], float)
    owner = qrng.choice(len(spec), queries, p=weights / weights.sum())
    qs = [frames(qrng, spec[d][2], 1, spectrum=shape)[0] for d in owner]
    watch = disk_watch(Path(root), seed).start()  # the device's own latency during the first pass (50 reads a second)
    first_at = time.monotonic()
    late = [mem.search(qs[0], k=50, m=m, mode="filtered", camera="front")[1].get("late_rows", 0.0)]
    first_s = time.perf_counter() - t0
    samples.append(memory_split())
    out: dict = {"open_s": round(open_s, 3), "open_plus_first_filtered_s": round(first_s, 3)}
    index_ms, filtered, stolen_at_start, stolen_at_100 = [], [], steal_ms(), None
    at_100 = float("inf")
    for i, q in enumerate(qs):
        if i == 100:
            stolen_at_100, at_100 = steal_ms(), time.monotonic()
        got, timing = mem.search(q, k=50, m=m, mode="filtered", camera="front")
        index_ms.append(timing["knn"])
        late.append(timing.get("late_rows", 0.0))
        filtered.append([(x.dataset, x.episode_id, x.step_id) for x in got])
    stolen = steal_ms()
    watch.stop()
    for name, window in (("first_pass", watch.summary()), ("after_100", watch.summary(since=at_100))):
        out.update({f"disk_watch_{k}_{name}": v for k, v in window.items()})
    out["cpu_steal_ms_first_pass"] = round(stolen - stolen_at_start, 1)  # the hypervisor's share of the wait
    out["cpu_steal_ms_after_100"] = round(stolen - stolen_at_100, 1) if stolen_at_100 is not None else None
    if cold_wait_ms is not None:  # rows ranked by their codes, the wait spent (the first query's included)
        out["cold_wait_ms"] = cold_wait_ms
        out["late_rows_first_pass"] = int(sum(late))
        out["late_queries_first_pass"] = int(sum(x > 0 for x in late))
        out["late_rows_after_100"] = int(sum(late[101:]))
    samples.append(memory_split())
    out["warmed_gb_first_pass"] = round(mem.warmer.bytes_read / 1e9, 2) if mem.warmer else 0.0
    if mem.warmer is not None:  # the warm passes measure the memory warmed: a controller after its first seconds
        mem.warmer.wait()
        done = mem.warmer.finished_at  # None: it was given nothing to read
        out["warmed_s_after_first_query"] = round(done - first_at, 2) if done is not None else 0.0
    out["memory_read_gb_s_before_warm"] = memory_read_gb_s()
    warm_ms, warm, stolen = [], [], steal_ms()
    for q in qs:  # again, every page these queries touch now mapped into the process
        got, timing = mem.search(q, k=50, m=m, mode="filtered", camera="front")
        warm_ms.append(timing["knn"])
        warm.append([(x.dataset, x.episode_id, x.step_id) for x in got])
    out["cpu_steal_ms_warm"] = round(steal_ms() - stolen, 1)
    samples.append(memory_split())
    paced_ms = []
    for q in qs[:PACED_QUERIES]:  # warm again, at a robot's rate: a pause before each query
        time.sleep(PACED_GAP_S)
        paced_ms.append(mem.search(q, k=50, m=m, mode="filtered", camera="front")[1]["knn"])
    mem.probe_segments = False  # the same warm queries searching every routed segment in full: the probe's gain
    unpruned_ms = [mem.search(q, k=50, m=m, mode="filtered", camera="front")[1]["knn"] for q in qs]
    mem.probe_segments = True
    loaded_before = memory_split().get("rss_anon", 0.0)
    for segs in mem._all_segments().values():  # every segment's index and ids in RAM (before the hierarchical
        # mode loads its float32 samples, a per-dataset cost): what serving all the frames costs
        for seg in segs:
            _ = seg.index, seg.ids()
    loaded = memory_split().get("rss_anon", 0.0)
    out["heap_gb_all_segments_loaded"] = round(loaded, 3)
    out["heap_growth_gb_loading_the_rest"] = round(loaded - loaded_before, 3)
    out["heap_bytes_per_frame_over_open"] = round((loaded - samples[0].get("rss_anon", 0.0)) * 1e9 / n, 1)
    index_bytes = sum(
        (seg._index_path.stat().st_size if seg._index_path else 0) + seg.ids()[1].nbytes + seg.ids()[0].codes.nbytes
        for segs in mem._all_segments().values()
        for seg in segs
    )
    out["index_ram_bytes_per_frame"] = round(index_bytes / n, 1)  # codes + lists + ids (the IVF file is read whole)
    records = LakeRecordStore(root)
    whole, hier_ms, hier = [], [], []
    # each mode in a pass of its own, like the warm index pass: interleaved, each query's hierarchical
    # search (float32 samples of every routed dataset) evicted from the CPU's caches what the next
    # whole search reads, which measured the two modes' interference, not either (3M: 6.16 ms
    # interleaved, 5.38 in its own pass)
    for q in qs:
        t = time.perf_counter()
        search_vector(mem, records, q, SearchParams(k=50, m=m, n=3, mode="filtered", camera="front"))
        whole.append((time.perf_counter() - t) * 1e3)
    for q in qs:
        t = time.perf_counter()
        got, _ = mem.search(q, k=50, m=m, mode="hierarchical", camera="front")
        hier_ms.append((time.perf_counter() - t) * 1e3)
        hier.append([(x.dataset, x.episode_id, x.step_id) for x in got])
    out["memory_read_gb_s_after_whole"] = memory_read_gb_s()
    serving_rss = rss_gb()  # before exact mode, which reads every vector (file-backed pages count in RSS)
    serving_mem = memory_split()
    samples.append(serving_mem)
    exact_ms, truth = [], []
    for q in qs[:recall_queries]:
        t = time.perf_counter()
        got, _ = mem.search(q, k=50, mode="exact", camera="front")
        exact_ms.append((time.perf_counter() - t) * 1e3)
        truth.append([(x.dataset, x.episode_id, x.step_id) for x in got])

    def recall(res, k):
        return round(float(np.mean([len(set(r[:k]) & set(t[:k])) / k for r, t in zip(res, truth)])), 4)

    def pct(xs, p):
        return round(float(np.percentile(xs, p)), 3)

    names = [spec[d][0] for d in owner]
    out.update(
        {
            "filtered_index_p50_ms": pct(index_ms, 50),
            "filtered_index_p99_ms": pct(index_ms, 99),
            "filtered_index_p99_ms_after_100": pct(index_ms[100:], 99) if len(index_ms) > 100 else None,
            "filtered_index_warm_p50_ms": pct(warm_ms, 50),
            "filtered_index_warm_p99_ms": pct(warm_ms, 99),
            "filtered_index_paced_10hz_p50_ms": pct(paced_ms, 50),
            "filtered_index_paced_10hz_p99_ms": pct(paced_ms, 99),
            "filtered_index_warm_unprobed_p50_ms": pct(unpruned_ms, 50),
            "probe_gain_warm": round(pct(unpruned_ms, 50) / max(pct(warm_ms, 50), 1e-9), 2),
            "whole_search_p50_ms": pct(whole, 50),
            "whole_search_p99_ms": pct(whole, 99),
            "hierarchical_p50_ms": pct(hier_ms, 50),
            "exact_p50_ms": pct(exact_ms, 50),
            "filtered_recall_at_10": recall(filtered, 10),
            "filtered_recall_at_50": recall(filtered, 50),
            "filtered_recall_at_50_warm": recall(warm, 50),  # the same queries, no row left to the disk
            "hierarchical_recall_at_10": recall(hier, 10),
            "hierarchical_recall_at_50": recall(hier, 50),
            "routing_accuracy": {
                r: round(
                    float(
                        np.mean([ds in mem.top_datasets(mem.check_query(q, "front"), m, "front", r) for q, ds in zip(qs, names)])
                    ),
                    4,
                )
                for r in ROUTERS
            },
            "peak_rss_gb_serving": round(serving_rss, 2),
            **{f"{k}_gb_serving": v for k, v in serving_mem.items()},
            **{f"{k}_gb_max_over_phases": max(s.get(k, 0.0) for s in samples) for k in ("rss_anon", "rss_file")},
            "peak_rss_gb_with_exact": round(rss_gb(), 2),
        }
    )
    return out


def own_prefect_server() -> bool:
    """Whether this run's builds will start the local Prefect server (flows/server.py): none runs for
    this PREFECT_HOME yet and no PREFECT_API_URL names another."""
    from flows import server

    return not os.environ.get("PREFECT_API_URL") and server.running() is None


def stop_own_prefect(own: bool) -> None:
    """At exit, the local Prefect server and warm runner this run started, when it started them (a
    server the user had running is left running); they would otherwise idle for
    RTCACHE_SERVER_IDLE_S (1800 s) after the bench."""
    if own:
        from flows import runner, server

        runner.stop()
        server.stop()


def main(argv=None) -> int:
    import shutil
    import subprocess
    import tempfile

    p = argparse.ArgumentParser()
    p.add_argument("--sizes", default="100000,1000000,3000000")
    p.add_argument("--datasets", type=int, default=20)
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--recall-queries", type=int, default=50, help="queries also run exactly (the ground truth)")
    p.add_argument("--sample-size", type=int, default=5000)
    p.add_argument("--m", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--spectrum", default="clusters", choices=SPECTRA, help="what the synthetic vectors assume (Spectrum)")
    p.add_argument("--evict", action="store_true", help="drop the lake's pages from the page cache before serving")
    p.add_argument(
        "--settle-max-s",
        type=float,
        default=300.0,
        help="with --evict: wait up to this long for the disk to absorb the lake's writes before serving (0: serve at once)",
    )
    p.add_argument("--keep", default=None, help="keep each size's lake under DIR/<size>")
    p.add_argument("--no-reindex", action="store_true", help="serve a lake kept by an earlier --keep run with its index as it is")
    p.add_argument(
        "--no-warm", action="store_true", help="serve without reading the segments' rows into the page cache (lake/warm.py)"
    )
    p.add_argument(
        "--cold-wait-ms",
        type=float,
        default=None,
        help="a query waits at most this long for rows the disk has not read, then ranks them by their codes (default: waits)",
    )
    p.add_argument("--serve", default=None, help=argparse.SUPPRESS)  # the fresh process
    p.add_argument("--n", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.serve:
        out = serve(a.serve, a.n, a.datasets, a.seed, a.queries, a.recall_queries, a.m, a.spectrum, not a.no_warm, a.cold_wait_ms)
        print(json.dumps(out))
        return 0
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "ERROR")
    atexit.register(stop_own_prefect, own_prefect_server())
    results = []
    for size in (int(x) for x in a.sizes.split(",")):
        work = Path(a.keep) / str(size) if a.keep else Path(tempfile.mkdtemp(prefix=f"rtcache-retrieval-{size}-"))
        try:
            row = {
                "n": size,
                "spectrum": a.spectrum,
                **build_lake(work, size, a.datasets, a.seed, a.sample_size, a.spectrum, not a.no_reindex),
            }
            if a.evict and a.settle_max_s > 0:
                row.update(settle(work, a.settle_max_s, a.seed))
            if a.evict:
                row["evicted_gb"] = round(evict(work) / 1e9, 2)
            child = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--serve",
                    str(work),
                    "--n",
                    str(size),
                    "--datasets",
                    str(a.datasets),
                    "--seed",
                    str(a.seed),
                    "--queries",
                    str(a.queries),
                    "--recall-queries",
                    str(a.recall_queries),
                    "--m",
                    str(a.m),
                    "--spectrum",
                    a.spectrum,
                    *(["--no-warm"] if a.no_warm else []),
                    *(["--cold-wait-ms", str(a.cold_wait_ms)] if a.cold_wait_ms is not None else []),
                ],
                capture_output=True,
                text=True,
            )
            if child.returncode:
                raise SystemExit(f"the serving process failed:\n{child.stderr[-3000:]}")
            row.update(json.loads(child.stdout.strip().splitlines()[-1]))
        finally:
            if not a.keep:
                shutil.rmtree(work, ignore_errors=True)
        results.append(row)
        if not a.json:
            print(f"n={row['n']}: " + "  ".join(f"{k}={v}" for k, v in row.items() if k != "n"), flush=True)
    if a.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
