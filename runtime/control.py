"""Controllers that act by retrieval: RT-Cache (retrieve, replay the next N stored actions, re-query)
and the VINN baseline (every step, a softmax(-distance)-weighted k-NN average of demo actions)."""

from __future__ import annotations

import time
from typing import Optional

import numpy as np

from runtime.confidence import check_fallback
from runtime.decisions import Decision, Replayed
from runtime.memory import Memory
from runtime.records import RecordStore
from runtime.search import SearchParams, StateQuery, search_vector
from schemas.defaults import VINN_K
from schemas.errors import RTCacheError


class RTCacheController:
    """Embed the active view's frame, retrieve (hierarchical by default), replay N actions."""

    name = "rtcache"

    def __init__(
        self,
        memory: Memory,
        records: RecordStore,
        encoder,
        params: SearchParams,
        state_dataset: Optional[str] = None,
        fallback: str = "none",
        fallback_controller=None,
    ):
        """`params.n` is the horizon (actions replayed per decision), `params.camera` the view;
        `state_dataset`: the dataset whose frame the robot's end-effector positions are in (image+state).
        `fallback` (runtime/confidence.py FALLBACKS): below the confidence threshold `params.min_confidence`,
        `hold` answers one zero action and `stop` none (both marked abstained: hand over), `vinn`
        the `fallback_controller`'s decision on the same embedding; `none` always acts."""
        memory.check_camera(params.camera)
        check_fallback(fallback, params.min_confidence)
        if fallback == "vinn" and fallback_controller is None:
            raise RTCacheError("--fallback vinn needs the VINN controller's demo dataset")
        self.memory, self.records, self.encoder = memory, records, encoder
        self.params = params
        self.horizon = params.n
        self.state_dataset = state_dataset
        self.fallback, self.fallback_controller = fallback, fallback_controller

    def decide(self, image: np.ndarray, state: Optional[np.ndarray] = None) -> Decision:
        """`state`: the end-effector position now (used by the image+state key, ignored otherwise)."""
        started = time.perf_counter()
        vec = self.encoder.embed([image])[0]
        embed_ms = (time.perf_counter() - started) * 1e3
        query_state = None
        if self.params.key == "image+state":
            if state is None or self.state_dataset is None:
                raise RTCacheError("the image+state key needs the end-effector position and the dataset it is measured in")
            query_state = StateQuery(np.asarray(state, np.float32), self.state_dataset)
        result = search_vector(self.memory, self.records, vec, self.params, state=query_state)
        timing = result["timing_ms"]
        retrieve = sum(v for k, v in timing.items() if k != "snippets")
        nbs = [
            Replayed(n["dataset"], n["episode_id"], n["step_id"], n["camera"], n["score"], n.get("state_distance_m"))
            for n in result["neighbours"][:1]
        ]
        decision = Decision(
            np.asarray(result["snippet"], np.float64)[:, :3],
            {"embed": embed_ms, "retrieve": retrieve, "fetch_snippet": timing.get("snippets", 0.0)},
            nbs,
            result["confidence"],
        )
        if self.fallback == "none" or result["confidence"]["above"]:
            return decision
        return self._fall_back(decision, vec)

    def _fall_back(self, decision: Decision, vec: np.ndarray) -> Decision:
        """Below the threshold: the fallback's answer, with this retrieval's timing and confidence."""
        if self.fallback == "vinn":
            other = self.fallback_controller.act(vec)
            timing = {k: decision.timing_ms[k] + other.timing_ms.get(k, 0.0) for k in decision.timing_ms}
            return Decision(other.actions[: self.horizon], timing, other.neighbours, decision.confidence, fell_back=True)
        hold = np.zeros((1 if self.fallback == "hold" else 0, 3))
        return Decision(hold, decision.timing_ms, decision.neighbours, decision.confidence, abstained=True)


class VINNController:
    """VINN (Pari et al.): k-NN over the in-domain demo frames of the same view; the action is the
    softmax(-distance)-weighted average of the neighbours' actions. One action per decision."""

    name = "vinn"
    horizon = 1

    def __init__(self, memory: Memory, encoder, view: str, dataset: str, k: int = VINN_K):
        from catalog.duck import connect

        encoder_name = memory.encoder
        con, _ = connect(memory.root, memory.version.id)
        try:
            rows = con.execute(
                """SELECT e.episode_id, e.step_id, e.vector, s.action FROM embeddings e
                                  JOIN steps s USING (dataset, episode_id, step_id)
                                  WHERE e.dataset = ? AND e.camera = ? AND e.encoder = ?
                                  ORDER BY e.episode_id, e.step_id""",
                [dataset, view, encoder_name],
            ).fetchall()
        finally:
            con.close()
        if not rows:
            raise RTCacheError(f"no in-domain frames of view {view!r} in {dataset} for VINN (encoder {encoder_name})")
        self.ids = [(dataset, r[0], int(r[1]), view) for r in rows]
        stored = np.asarray([r[2] for r in rows], np.float32)
        self.vectors = stored / np.maximum(np.linalg.norm(stored, axis=1, keepdims=True), 1e-12)
        self.actions = np.asarray([r[3] for r in rows], np.float64)[:, :3]
        self.encoder, self.k = encoder, k

    def decide(self, image: np.ndarray, state: Optional[np.ndarray] = None) -> Decision:
        """`state` is ignored: VINN's key is the image."""
        started = time.perf_counter()
        query = self.encoder.embed([image])[0]
        embed_ms = (time.perf_counter() - started) * 1e3
        decision = self.act(query)
        decision.timing_ms["embed"] = embed_ms
        return decision

    def act(self, query: np.ndarray) -> Decision:
        """The decision for an embedding already computed (RT-Cache's `--fallback vinn` reuses its own)."""
        started = time.perf_counter()
        query = query / max(np.linalg.norm(query), 1e-12)
        distances = np.sqrt(np.maximum(2.0 - 2.0 * (self.vectors @ query), 0.0))
        top = np.argsort(distances, kind="stable")[: self.k]
        weights = np.exp(-(distances[top] - distances[top].min()))
        weights /= weights.sum()
        action = (weights[:, None] * self.actions[top]).sum(0, keepdims=True)
        retrieve_ms = (time.perf_counter() - started) * 1e3
        best = self.ids[top[0]]
        replayed = Replayed(*best, float(1.0 - distances[top[0]] ** 2 / 2.0))
        return Decision(action, {"embed": 0.0, "retrieve": retrieve_ms, "fetch_snippet": 0.0}, [replayed])
