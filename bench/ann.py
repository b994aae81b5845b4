"""The ANN library choice, measured: faiss IVF-RaBitQ (1 and 2 bits, rescored from float16; the
memory's default), PCA projections (128/256/512 dims) + IVF-SQ8 rescored from float16, faiss IVF-SQ8
and usearch HNSW (int8 and float16) side by side on one block of the retrieval bench's memory (one
dataset of `--n` frames, 2176-d unit vectors, clustered episodes), one query thread, in one run,
under either assumption about the vectors' spectrum (`--spectrum`, bench/retrieval.py Spectrum).

    .venv/bin/python bench/ann.py [--n 50000] [--queries 200] [--spectrum clusters|powerlaw] [--json]

Per configuration: build time (2 threads), file size, RAM bytes a row (codes, lists, ids; the
float16 rescoring rows stay on disk), open time, p50 query latency, candidate recall (the exact
top 50 among the candidates before rescoring) and recall@10/@50 against an exact float32 scan of
the stored values. The memory uses the winner (lake/ann.py); README "Open-X scale" has the figures."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.retrieval import DIM, SPECTRA, Spectrum, frames, synth  # noqa: E402


def recall(got, truth, k: int) -> float:
    return round(float(np.mean([len(set(np.asarray(g)[:k].tolist()) & set(t[:k].tolist())) / k for g, t in zip(got, truth)])), 4)


def timed(fn, queries) -> tuple[float, list]:
    lat, got = [], []
    for q in queries:
        t = time.perf_counter()
        got.append(fn(q))
        lat.append((time.perf_counter() - t) * 1e3)
    return round(float(np.median(lat)), 3), got


def rescore(x16: np.ndarray, ids: np.ndarray, q: np.ndarray, k: int = 50) -> np.ndarray:
    """The k best of the candidate `ids` by their stored float16 vectors against the float32 query."""
    return ids[np.argsort(-(x16[ids].astype(np.float32) @ q))[:k]]


def candidate_recall(cands, truth) -> float:
    return round(float(np.mean([len(set(np.asarray(c).tolist()) & set(t[:50].tolist())) / 50 for c, t in zip(cands, truth)])), 4)


def rescored_row(config: str, search, x16, queries, truth, path: str, build: float, open_ms) -> dict:
    """One configuration's row: `search(q)` gives a query's candidate ids, rescored from float16."""
    pool = []

    def one(q):
        ids = search(q)
        ids = ids[ids >= 0]
        pool.append(ids)
        return rescore(x16, ids, q)

    p50, got = timed(one, queries)
    size = os.path.getsize(path)
    return {
        "library": "faiss",
        "config": config,
        "p50_ms": p50,
        "candidate_recall": candidate_recall(pool, truth),
        "recall_at_10": recall(got, truth, 10),
        "recall_at_50": recall(got, truth, 50),
        "build_s": round(build, 1),
        "open_ms": None if open_ms is None else round(open_ms, 1),
        "mb": round(size / 1e6),
        "ram_bytes_per_row": round(size / len(x16)),
    }


def rabitq_rows(x16, xf, queries, truth, work: str, rng) -> list[dict]:
    """IVF (sqrt(n) lists) over b-bit RaBitQ codes of the full vectors, the best R codes rescored."""
    import faiss

    n = len(xf)
    rows = []
    for bits in (1, 2):
        faiss.omp_set_num_threads(2)
        t = time.perf_counter()
        nlist = max(1, min(int(np.sqrt(n)), n // 39))
        index = faiss.IndexIVFRaBitQ(faiss.IndexFlatIP(DIM), DIM, nlist, faiss.METRIC_INNER_PRODUCT, True, bits)
        index.cp.niter = 10
        index.train(xf[rng.choice(n, min(n, 39 * nlist), replace=False)])
        index.add(xf)
        build = time.perf_counter() - t
        path = f"{work}/rabitq{bits}.faiss"
        faiss.write_index(index, path)
        t = time.perf_counter()
        index = faiss.read_index(path)
        open_ms = (time.perf_counter() - t) * 1e3
        faiss.omp_set_num_threads(1)
        for nprobe, cands in ((8, 100), (16, 100), (16, 200)):
            params = faiss.IVFRaBitQSearchParameters()
            params.nprobe, params.qb = nprobe, 8
            rows.append(
                rescored_row(
                    f"IVF{nlist}-RaBitQ {bits}-bit nprobe {nprobe} rescore {cands}",
                    lambda q, cands=cands, params=params, index=index: index.search(q[None], cands, params=params)[1][0],
                    x16,
                    queries,
                    truth,
                    path,
                    build,
                    open_ms,
                )
            )
    return rows


def pca_rows(x16, xf, queries, truth, work: str, rng) -> list[dict]:
    """A projection on the top `dims` eigenvectors of a sample's second moments (uncentred: a centred
    PCA, faiss PCAMatrix, subtracts the mean, which changes inner-product rankings when the frames
    share a large mean, as a dataset's do), IVF-SQ8 over it (sqrt(n) lists, nprobe 16), the best R
    candidates rescored from float16: candidate recall says what the projection keeps."""
    import faiss

    n = len(xf)
    rows = []
    sample = xf[rng.choice(n, min(n, 20000), replace=False)]
    _, vecs = np.linalg.eigh(sample.T.astype(np.float64) @ sample / len(sample))
    for dims in (128, 256, 512):
        faiss.omp_set_num_threads(2)
        t = time.perf_counter()
        basis = np.ascontiguousarray(vecs[:, ::-1][:, :dims], np.float32)
        nlist = max(1, min(int(np.sqrt(n)), n // 39))
        ivf = faiss.IndexIVFScalarQuantizer(
            faiss.IndexFlatIP(dims), dims, nlist, faiss.ScalarQuantizer.QT_8bit, faiss.METRIC_INNER_PRODUCT
        )
        ivf.train(sample @ basis)
        ivf.add(xf @ basis)
        build = time.perf_counter() - t
        path = f"{work}/pca{dims}.faiss"
        faiss.write_index(ivf, path)
        faiss.omp_set_num_threads(1)
        ivf.nprobe = 16
        for cands in (100, 200, 500):
            rows.append(
                rescored_row(
                    f"proj{dims} IVF{nlist}-SQ8 nprobe 16 rescore {cands}",
                    lambda q, cands=cands, ivf=ivf, basis=basis: ivf.search((q @ basis)[None], cands)[1][0],
                    x16,
                    queries,
                    truth,
                    path,
                    build,
                    None,
                )
            )
    return rows


def faiss_rows(x16, xf, queries, truth, work: str, rng) -> list[dict]:
    import faiss

    n = len(xf)
    rows = []
    for nlist in (int(np.sqrt(n)), int(4 * np.sqrt(n))):
        faiss.omp_set_num_threads(2)
        t = time.perf_counter()
        index = faiss.IndexIVFScalarQuantizer(
            faiss.IndexFlatIP(DIM), DIM, nlist, faiss.ScalarQuantizer.QT_8bit, faiss.METRIC_INNER_PRODUCT
        )
        index.train(xf[rng.choice(n, min(n, 40 * nlist), replace=False)])
        index.add(xf)
        build = time.perf_counter() - t
        path = f"{work}/ivf{nlist}.faiss"
        faiss.write_index(index, path)
        t = time.perf_counter()
        mapped = faiss.read_index(path, faiss.IO_FLAG_MMAP)
        open_ms = (time.perf_counter() - t) * 1e3
        faiss.omp_set_num_threads(1)
        for nprobe in (4, 8, 16, 32):
            mapped.nprobe = nprobe
            for cands in (50, 200):

                def one(q, cands=cands, mapped=mapped):
                    _, ids = mapped.search(q[None], cands)
                    ids = ids[0][ids[0] >= 0]
                    if cands > 50:  # rescore from the stored float16 vectors
                        ids = rescore(x16, ids, q)
                    return ids

                p50, got = timed(one, queries)
                rows.append(
                    {
                        "library": "faiss",
                        "config": f"IVF-SQ8 nlist {nlist} nprobe {nprobe}" + (f" rescore {cands}" if cands > 50 else ""),
                        "p50_ms": p50,
                        "recall_at_10": recall(got, truth, 10),
                        "recall_at_50": recall(got, truth, 50),
                        "build_s": round(build, 1),
                        "open_ms": round(open_ms, 1),
                        "mb": round(os.path.getsize(path) / 1e6),
                    }
                )
    return rows


def usearch_rows(x16, queries, truth, work: str) -> list[dict]:
    from usearch.index import Index

    rows = []
    # int8 under `cos` too: usearch scales each vector for it, the best int8 can do with unit rows
    for dtype, metric in (("i8", "ip"), ("i8", "cos"), ("f16", "ip")):
        for m in (16, 32):
            t = time.perf_counter()
            index = Index(ndim=DIM, metric=metric, dtype=dtype, connectivity=m, expansion_add=128)
            index.add(np.arange(len(x16), dtype=np.uint64), x16, threads=2)
            build = time.perf_counter() - t
            path = f"{work}/hnsw-{dtype}-{metric}-{m}.usearch"
            index.save(path)
            t = time.perf_counter()
            view = Index.restore(path, view=True)
            open_ms = (time.perf_counter() - t) * 1e3
            for ef, cands in ((32, 50), (64, 50), (128, 50)) + (((64, 100),) if dtype == "i8" else ()):
                view.expansion_search = ef

                def one(q, cands=cands, view=view):
                    keys = view.search(q.astype(np.float16), cands, threads=1).keys
                    if cands > 50:  # rescore from the stored float16 vectors
                        keys = rescore(x16, keys, q)
                    return keys

                p50, got = timed(one, queries)
                rows.append(
                    {
                        "library": "usearch",
                        "config": f"HNSW {dtype} {metric} M {m} ef {ef}" + (f" rescore {cands}" if cands > 50 else ""),
                        "p50_ms": p50,
                        "recall_at_10": recall(got, truth, 10),
                        "recall_at_50": recall(got, truth, 50),
                        "build_s": round(build, 1),
                        "open_ms": round(open_ms, 1),
                        "mb": round(os.path.getsize(path) / 1e6),
                    }
                )
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=50_000)
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--spectrum", default="clusters", choices=SPECTRA)
    p.add_argument("--only-compact", action="store_true", help="only the RaBitQ and PCA rows (the HNSW and SQ8 ones take long)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    shape = Spectrum(a.spectrum, a.seed)
    spec, rng = synth(a.n * 20, 20, a.seed, shape)
    _, _, clusters = spec[0]
    x = frames(rng, clusters, a.n, spectrum=shape)
    queries = frames(rng, clusters, a.queries, spectrum=shape)
    x16 = x.astype(np.float16)
    xf = x16.astype(np.float32)  # the stored values: the ground truth is exact over them
    truth = np.argsort(-(queries @ xf.T), axis=1)[:, :50]
    with tempfile.TemporaryDirectory() as work:
        rows = rabitq_rows(x16, xf, queries, truth, work, rng) + pca_rows(x16, xf, queries, truth, work, rng)
        if not a.only_compact:
            rows += faiss_rows(x16, xf, queries, truth, work, rng) + usearch_rows(x16, queries, truth, work)
    if a.json:
        print(json.dumps({"n": a.n, "queries": a.queries, "spectrum": a.spectrum, "rows": rows}))
        return 0
    print(f"one block of {a.n} x {DIM} ({a.spectrum} spectrum), {a.queries} queries, one query thread")
    for r in rows:
        print(
            f"{r['library']:>8} {r['config']:<44} p50 {r['p50_ms']:7.3f} ms  cand {r.get('candidate_recall', '-')!s:>6}"
            f"  r@10 {r['recall_at_10']:.3f}  r@50 {r['recall_at_50']:.3f}  build {r['build_s']:5.1f} s"
            f"  {r['mb']} MB  {r.get('ram_bytes_per_row', '-')} B/row"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
