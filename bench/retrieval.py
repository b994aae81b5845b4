"""Retrieval on a synthetic memory shaped like the real one: ~60 datasets of very unequal sizes, each a
mixture of clusters, episodes of ~30 temporally correlated frames, 2176-d unit vectors.

    .venv/bin/python bench/retrieval.py [--n 100000] [--queries 200] [--sample-size 5000] [--m 3] [--json]

For each mode (exact, filtered, hierarchical) it prints p50/p99 single-query latency, recall@10 and
recall@50 against exact search, build time and resident memory, in one run, using runtime/memory.py's
search code over in-process arrays (float32). Queries are held-out frames drawn like the memory.
`build_s` is the time to make the memory searchable (synthesis and loading included for every mode;
`filtered` adds its IVF build: k-means lists over every dataset of at least 20k frames)."""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DIM = 2176


def synth(n: int, n_datasets: int, seed: int):
    rng = np.random.default_rng(seed)
    sizes = np.exp(rng.uniform(np.log(1000), np.log(100_000), n_datasets))
    sizes = np.maximum(200, (sizes / sizes.sum() * n).astype(int))
    datasets = []
    for d, size in enumerate(sizes):
        center = rng.normal(0, 1, DIM).astype(np.float32)
        k = int(rng.integers(5, 20))
        clusters = center + 0.6 * rng.normal(0, 1, (k, DIM)).astype(np.float32)
        datasets.append((f"ds{d:02d}", int(size), clusters))
    return datasets, rng


def frames(rng, clusters, count: int, episode_len: int = 30):
    """Episodes: a random walk around one cluster centre, ~30 correlated frames each."""
    out = np.empty((count, DIM), np.float32)
    i = 0
    while i < count:
        n = min(episode_len, count - i)
        c = clusters[rng.integers(len(clusters))]
        walk = np.cumsum(0.08 * rng.normal(0, 1, (n, DIM)).astype(np.float32), axis=0)
        out[i : i + n] = c + 0.3 * rng.normal(0, 1, DIM).astype(np.float32) + walk
        i += n
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out


def rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=100_000)
    p.add_argument("--datasets", type=int, default=60)
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--sample-size", type=int, default=5000)
    p.add_argument("--m", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    from runtime.memory import Block, Memory

    t0 = time.perf_counter()
    spec, rng = synth(a.n, a.datasets, a.seed)
    full, local, queries = [], [], []
    for name, size, clusters in spec:
        v = frames(rng, clusters, size)
        eps = [f"e{i // 30}" for i in range(size)]
        full.append(Block(name, "front", eps, np.arange(size) % 30, v))
        pick = np.sort(rng.choice(size, min(a.sample_size, size), replace=False))
        local.append(Block(name, "front", [eps[i] for i in pick], (np.arange(size) % 30)[pick], v[pick]))
    weights = np.array([s for _, s, _ in spec], float)
    for qd in rng.choice(len(spec), a.queries, p=weights / weights.sum()):
        queries.append(frames(rng, spec[qd][2], 1)[0])
    mem = Memory.from_blocks("synthetic", full, local)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    mem.build_ivf()
    ivf_build_s = time.perf_counter() - t0

    def run(mode, router="calibrated"):
        lat, res = [], []
        for q in queries:
            t = time.perf_counter()
            got, _ = mem.search(q, k=50, m=a.m, mode=mode, camera="front", router=router)
            lat.append((time.perf_counter() - t) * 1e3)
            res.append([(n.dataset, n.episode_id, n.step_id) for n in got])
        return np.asarray(lat), res

    out = {"n": int(sum(s for _, s, _ in spec)), "datasets": len(spec), "queries": a.queries, "m": a.m,
           "sample_size": a.sample_size, "modes": {}}
    exact_lat, truth = run("exact")
    # routed modes with the calibrated router (the default) and the paper's plain centroid cosine
    for mode, router in (("exact", None), ("filtered", "calibrated"), ("hierarchical", "calibrated"),
                         ("filtered", "centroid"), ("hierarchical", "centroid")):
        lat, res = (exact_lat, truth) if mode == "exact" else run(mode, router)
        mode = mode if router in (None, "calibrated") else f"{mode}/centroid"
        r10 = np.mean([len(set(r[:10]) & set(t[:10])) / 10 for r, t in zip(res, truth)])
        r50 = np.mean([len(set(r[:50]) & set(t[:50])) / 50 for r, t in zip(res, truth)])
        out["modes"][mode] = {"p50_ms": round(float(np.percentile(lat, 50)), 3), "p99_ms": round(float(np.percentile(lat, 99)), 3),
                              "recall_at_10": round(float(r10), 4), "recall_at_50": round(float(r50), 4),
                              "build_s": round(build_s + (ivf_build_s if mode == "filtered" else 0.0), 2),
                              "memory_gb": round(rss_gb(), 2)}
    # one whole `search` call (embedding excluded): retrieval + N=3 snippets from a record store
    from runtime.records import LakeRecordStore
    from runtime.search import SearchParams, search_vector

    class SyntheticRecords(LakeRecordStore):
        def __init__(self):
            self._acts = rng.normal(0, 0.01, (30, 7)).astype(np.float32)

        def actions(self, dataset, episode_id, start, n):
            return self._acts[start : start + n]

    recs = SyntheticRecords()
    lat = []
    for q in queries[:50]:
        t = time.perf_counter()
        search_vector(mem, recs, q, SearchParams(k=50, m=a.m, n=3, mode="hierarchical", camera="front"))
        lat.append((time.perf_counter() - t) * 1e3)
    out["whole_search_hierarchical_p50_ms"] = round(float(np.percentile(lat, 50)), 3)
    if a.json:
        print(json.dumps(out))
    else:
        print(f"n={out['n']} datasets={out['datasets']} queries={a.queries} m={a.m} S={a.sample_size}")
        for mode, r in out["modes"].items():
            print(f"{mode:>13}: " + "  ".join(f"{k}={v}" for k, v in r.items()))
        print(f"whole search call (hierarchical, N=3 snippets, embedding excluded): p50 {out['whole_search_hierarchical_p50_ms']} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
