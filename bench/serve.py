"""`rtcache serve` against the in-process call, in one run:

- vector queries on a synthetic lake of `--frames` frames (the real schemas and index stage,
  bench/_lake.py; the server started with `--no-encoder`): the request overhead over the same
  filtered search in-process, interleaved query by query; throughput and latency with 1, 4 and 16
  concurrent clients (each its own connection; no client starves: p99 / p50 and the worst client's
  p50); the server's peak memory (VmHWM) beside a fresh in-process memory's after the same queries;
- image queries on a small memory embedded with the tiny random dinov2-siglip models (fixtures,
  `rtcache build`): the served image query against the in-process embed + search.

    .venv/bin/python bench/serve.py [--frames 1000000] [--queries 200] [--keep DIR] [--json]"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench._lake import ENCODER  # noqa: E402
from bench._report import print_result  # noqa: E402


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def vm_hwm_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return round(int(line.split()[1]) / 1024, 1)
    return float("nan")


def pcts(ms: list[float]) -> dict:
    return {"p50_ms": round(statistics.median(ms), 3), "p99_ms": round(float(np.percentile(ms, 99)), 3)}


def start_server(root: Path, *extra: str) -> tuple[subprocess.Popen, str, int]:
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "flows.cli", "serve", "--root", str(root), "--port", str(port), *extra],
        cwd=REPO,
        env={**os.environ, "RTCACHE_RUNNER": "off"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 300
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=1) as resp:
                if resp.status == 200:
                    return proc, f"ws://127.0.0.1:{port}", port
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"rtcache serve did not start: {proc.stderr.read()[-800:]}") from None
            time.sleep(0.2)


IN_PROCESS = """
import sys, json, numpy as np
from runtime.memory import Memory
from runtime.factory import make_record_store
from runtime.search import SearchParams, search_vector
root, n = sys.argv[1], int(sys.argv[2])
q = np.load(sys.argv[3])
m = Memory.open(root, "dinov2-siglip"); r = make_record_store(root, None); sp = SearchParams(**json.loads(sys.argv[4]))
for v in q[:n]:
    search_vector(m, r, v, sp)
print([l for l in open("/proc/self/status") if l.startswith("VmHWM")][0].split()[1])
"""


def vector_phase(root: Path, queries: np.ndarray, params: dict) -> dict:
    from runtime.factory import make_record_store
    from runtime.memory import Memory
    from runtime.search import SearchParams, search_vector
    from serve.client import ServeClient

    server, url, port = start_server(root, "--no-encoder")
    try:
        client = ServeClient(url)
        memory, records, sp = Memory.open(str(root), ENCODER), make_record_store(str(root), None), SearchParams(**params)
        for q in queries[:20]:  # both sides warmed the same way
            client.search(vector=q, params=params)
            search_vector(memory, records, q, sp)
        out: dict = {}
        for phase in ("first_pass", "warm"):  # the same queries twice: pages first touched, then mapped
            local_ms, remote_ms = [], []
            for q in queries:  # interleaved, query by query
                t = time.perf_counter()
                search_vector(memory, records, q, sp)
                local_ms.append((time.perf_counter() - t) * 1e3)
                t = time.perf_counter()
                client.search(vector=q, params=params)
                remote_ms.append((time.perf_counter() - t) * 1e3)
            out[f"vector_in_process_{phase}"] = pcts(local_ms)
            out[f"vector_served_{phase}"] = pcts(remote_ms)
            out[f"vector_overhead_p50_ms_{phase}"] = round(statistics.median([r - lo for r, lo in zip(remote_ms, local_ms)]), 3)
        out["target_vector_overhead_ms"] = 1.0
        for n in (1, 4, 16):
            lat: list[list[float]] = [[] for _ in range(n)]

            def run(i: int, n: int = n, lat: list = lat) -> None:
                c = ServeClient(url)
                for q in queries[i::n][: max(10, len(queries) // n)]:
                    t = time.perf_counter()
                    c.search(vector=q, params=params)
                    lat[i].append((time.perf_counter() - t) * 1e3)
                c.close()

            threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
            t0 = time.perf_counter()
            for th in threads:
                th.start()
            for th in threads:
                th.join()
            wall = time.perf_counter() - t0
            flat = [x for xs in lat for x in xs]
            stats = pcts(flat)
            out[f"clients_{n}"] = {
                **stats,
                "qps": round(len(flat) / wall, 1),
                "p99_over_p50": round(stats["p99_ms"] / stats["p50_ms"], 2),
                "worst_client_p50_ms": round(max(statistics.median(x) for x in lat), 3),
            }
        out["server_stage_p50_ms"] = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/info", timeout=5).read())[
            "stage_p50_ms"
        ]
        out["server_vm_hwm_mb"] = vm_hwm_mb(server.pid)
        client.close()
    finally:
        server.terminate()
        server.wait(timeout=30)
    with tempfile.NamedTemporaryFile(suffix=".npy") as tmp:
        np.save(tmp.name, queries)
        done = subprocess.run(
            [sys.executable, "-c", IN_PROCESS, str(root), str(len(queries)), tmp.name, json.dumps(params)],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
        )
    out["in_process_vm_hwm_mb"] = round(int(done.stdout.strip().splitlines()[-1]) / 1024, 1)
    return out


def image_phase(work: Path, queries: int) -> dict:
    """Tiny dinov2-siglip: the served image query against in-process embed + search."""
    from flows.cli import main as cli
    from runtime.factory import make_record_store
    from runtime.memory import Memory
    from runtime.search import SearchParams, search_vector
    from serve.client import ServeClient
    from transforms.encoders import load_encoder, resolve_encoder, write_tiny_models
    from transforms.fixtures import write_fixtures

    root, models = work / "image-root", work / "models"
    if not (root / "lake" / "versions").is_dir():
        write_tiny_models(str(models))
        dirs = write_fixtures(work / "fx", ["jaco_play", "bridge"], episodes=4, seed=0, image_size=128)
        assert (
            cli(["build", *[f"--source={d}" for d in dirs], "--model-dir", str(models), "--no-publish", "--root", str(root)]) == 0
        )
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (128, 128, 3), dtype=np.uint8) for _ in range(queries)]
    params = {"k": 50, "m": 2, "camera": "front"}
    server, url, _ = start_server(root, "--model-dir", str(models))
    try:
        client = ServeClient(url)
        memory, records = Memory.open(str(root), ENCODER), make_record_store(str(root), None)
        encoder = load_encoder(resolve_encoder(ENCODER, str(models)), "cpu")
        sp = SearchParams(**params)
        for img in images[:10]:
            client.search(image=img, params=params)
            search_vector(memory, records, encoder.embed([img])[0], sp)
        local_ms, remote_ms = [], []
        for img in images:
            t = time.perf_counter()
            search_vector(memory, records, encoder.embed([img])[0], sp)
            local_ms.append((time.perf_counter() - t) * 1e3)
            t = time.perf_counter()
            client.search(image=img, params=params)
            remote_ms.append((time.perf_counter() - t) * 1e3)
        client.close()
    finally:
        server.terminate()
        server.wait(timeout=30)
    return {
        "image_in_process": pcts(local_ms),
        "image_served": pcts(remote_ms),
        "image_overhead_p50_ms": round(statistics.median([r - lo for r, lo in zip(remote_ms, local_ms)]), 3),
        "target_image_overhead_ms": 2.0,
    }


def main() -> None:
    from lake.threads import one_blas_thread

    with one_blas_thread():  # as the server and the sim's rollout run: one BLAS thread
        _main()


def _main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=1_000_000)
    p.add_argument("--datasets", type=int, default=20)
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep", default=None, help="work directory to keep (and reuse: each lake is built once)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    from bench.retrieval import DIM

    work = Path(a.keep or tempfile.mkdtemp(prefix="rtcache-bench-serve-"))
    root = work / "root"
    t0 = time.perf_counter()
    if not (root / "lake" / "versions").is_dir():
        from bench.retrieval import build_lake

        build_lake(root, a.frames, a.datasets, a.seed, 2000)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(a.seed + 1)
    queries = rng.normal(0, 1, (a.queries, DIM)).astype(np.float32)
    queries /= np.linalg.norm(queries, axis=1, keepdims=True)
    result = {"frames": a.frames, "build_s": round(build_s, 1)}
    result.update(vector_phase(root, queries, {"k": 50, "m": 3, "mode": "filtered", "camera": "front"}))
    result.update(image_phase(work, min(a.queries, 100)))
    print_result(result, a.json)


if __name__ == "__main__":
    main()
