"""Controllers that act by retrieval: RT-Cache (retrieve, replay the next N stored actions, re-query)
and the VINN baseline (every step, a softmax(-distance)-weighted k-NN average of demo actions)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from runtime.memory import Memory
from runtime.records import LakeRecordStore
from runtime.search import SearchParams, search_vector
from schemas.errors import RTCacheError


_THREADPOOLS = None


def one_blas_thread():
    """A context in which numpy's BLAS (OpenBLAS) runs on one thread. Its worker threads spin for
    ~0.1 s after every multi-threaded call, on the same cores as torch's OpenMP pool: in a decision
    loop that alternates retrieval (numpy) and embedding (torch), that made the embedding after each
    retrieval ~8x slower (12 -> 100 ms a tiny-model frame, 2 cores, measured). Mat-vec retrieval is
    memory-bound, so one BLAS thread costs it nothing; torch's own pool is left as it is."""
    global _THREADPOOLS
    from threadpoolctl import ThreadpoolController

    if _THREADPOOLS is None:
        _THREADPOOLS = ThreadpoolController()
    return _THREADPOOLS.limit(limits=1, user_api="blas")


@dataclass
class Decision:
    actions: np.ndarray  # [n, 3] translations to replay
    timing_ms: dict[str, float]
    neighbours: list[tuple[str, str, int, str]] = field(default_factory=list)  # (dataset, episode, step, camera)


class RTCacheController:
    """Embed the active view's frame, retrieve (hierarchical by default), replay N actions."""

    name = "rtcache"

    def __init__(self, memory: Memory, records: LakeRecordStore, encoder, view: str, horizon: int = 3,
                 mode: str = "hierarchical", m: int = 3, k: int = 16, choice: str = "best", router: str = "subcentroid"):
        memory.check_camera(view)
        self.memory, self.records, self.encoder = memory, records, encoder
        self.params = SearchParams(k=k, m=m, n=horizon, mode=mode, camera=view, choice=choice, router=router)
        self.horizon = horizon

    def decide(self, image: np.ndarray) -> Decision:
        t = time.perf_counter()
        vec = self.encoder.embed([image])[0]
        embed_ms = (time.perf_counter() - t) * 1e3
        r = search_vector(self.memory, self.records, vec, self.params)
        tm = r["timing_ms"]
        retrieve = sum(v for k, v in tm.items() if k != "snippets")
        nbs = [(n["dataset"], n["episode_id"], n["step_id"], n["camera"]) for n in r["neighbours"][:1]]
        return Decision(np.asarray(r["snippet"], np.float64)[:, :3], {"embed": embed_ms, "retrieve": retrieve,
                                                                       "fetch_snippet": tm.get("snippets", 0.0)}, nbs)


class VINNController:
    """VINN (Pari et al.): k-NN over the in-domain demo frames of the same view; the action is the
    softmax(-distance)-weighted average of the neighbours' actions. One action per decision."""

    name = "vinn"
    horizon = 1

    def __init__(self, root: str, version: Optional[str], encoder, encoder_name: str, view: str, dataset: str, k: int = 5):
        from catalog.duck import connect

        con, _ = connect(root, version)
        try:
            rows = con.execute("""SELECT e.episode_id, e.step_id, e.vector, s.action FROM embeddings e
                                  JOIN steps s USING (dataset, episode_id, step_id)
                                  WHERE e.dataset = ? AND e.camera = ? AND e.encoder = ?
                                  ORDER BY e.episode_id, e.step_id""", [dataset, view, encoder_name]).fetchall()
        finally:
            con.close()
        if not rows:
            raise RTCacheError(f"no in-domain frames of view {view!r} in {dataset} for VINN (encoder {encoder_name})")
        self.ids = [(dataset, r[0], int(r[1]), view) for r in rows]
        v = np.asarray([r[2] for r in rows], np.float32)
        self.vectors = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
        self.actions = np.asarray([r[3] for r in rows], np.float64)[:, :3]
        self.encoder, self.k = encoder, k

    def decide(self, image: np.ndarray) -> Decision:
        t = time.perf_counter()
        q = self.encoder.embed([image])[0]
        embed_ms = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        q = q / max(np.linalg.norm(q), 1e-12)
        d = np.sqrt(np.maximum(2.0 - 2.0 * (self.vectors @ q), 0.0))
        top = np.argsort(d, kind="stable")[: self.k]
        w = np.exp(-(d[top] - d[top].min()))
        w /= w.sum()
        action = (w[:, None] * self.actions[top]).sum(0, keepdims=True)
        ms = (time.perf_counter() - t) * 1e3
        return Decision(action, {"embed": embed_ms, "retrieve": ms, "fetch_snippet": 0.0}, [self.ids[top[0]]])
