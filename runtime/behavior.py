"""The Behavior Retrieval baseline at deployment: a behaviour-cloning policy over the frozen image
embedding and the end-effector position, run in numpy, with no retrieval in the loop (trained by
transforms/behavior.py, cached under ROOT by flows/evaluation/behavior.py).

The policy file (`policy.npz`): `w0, b0, w1, b1, ...` (Linear layers, ReLU between them), `origin`
(the demos' start position: positions enter relative to it), `position_scale`, `action_scale` and
`horizon` (translations predicted per decision)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import numpy as np

from runtime.decisions import Decision
from schemas.errors import RTCacheError


class BCPolicy:
    def __init__(
        self, layers: list[tuple[np.ndarray, np.ndarray]], origin, position_scale: float, action_scale: float, horizon: int
    ):
        self.layers = [(np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in layers]
        self.origin = np.asarray(origin, np.float32).reshape(3)
        self.position_scale, self.action_scale, self.horizon = float(position_scale), float(action_scale), int(horizon)

    @classmethod
    def load(cls, path: str | Path) -> "BCPolicy":
        try:
            with np.load(path) as f:
                n = sum(1 for k in f.files if k.startswith("w"))
                layers = [(f[f"w{i}"], f[f"b{i}"]) for i in range(n)]
                return cls(layers, f["origin"], float(f["position_scale"]), float(f["action_scale"]), int(f["horizon"]))
        except (OSError, KeyError, ValueError) as exc:
            raise RTCacheError(f"{path}: not a readable BC policy ({str(exc).splitlines()[0]})") from None

    def save(self, path: str | Path) -> None:
        arrays = {f"{k}{i}": a for i, (w, b) in enumerate(self.layers) for k, a in (("w", w), ("b", b))}
        with open(path, "wb") as out:
            np.savez(
                out,
                **arrays,
                origin=self.origin,
                position_scale=np.float32(self.position_scale),
                action_scale=np.float32(self.action_scale),
                horizon=np.int32(self.horizon),
            )

    @property
    def parameters(self) -> int:
        return int(sum(w.size + b.size for w, b in self.layers))

    def act(self, embedding: np.ndarray, position: np.ndarray) -> np.ndarray:
        """[horizon, 3] translations for this frame's embedding at this end-effector position."""
        unit = np.asarray(embedding, np.float32) / max(float(np.linalg.norm(embedding)), 1e-12)
        x = np.concatenate([unit, (np.asarray(position, np.float32) - self.origin) / self.position_scale])
        for i, (w, b) in enumerate(self.layers):
            x = w @ x + b
            if i < len(self.layers) - 1:
                x = np.maximum(x, 0.0)
        return (x.reshape(self.horizon, 3) * self.action_scale).astype(np.float64)


class BRController:
    """Embed the active view, run the BC policy, replay the first `horizon` translations."""

    name = "br"

    def __init__(self, policy: BCPolicy, encoder, horizon: int = 1):
        if not 1 <= horizon <= policy.horizon:
            raise RTCacheError(f"the BR policy predicts {policy.horizon} translations a decision: horizon 1 to {policy.horizon}")
        self.policy, self.encoder, self.horizon = policy, encoder, horizon

    def decide(self, image: np.ndarray, state: Optional[np.ndarray] = None) -> Decision:
        if state is None:
            raise RTCacheError("the BR policy needs the end-effector position with every frame")
        started = time.perf_counter()
        vec = self.encoder.embed([image])[0]
        embed_ms = (time.perf_counter() - started) * 1e3
        started = time.perf_counter()
        actions = self.policy.act(vec, state)[: self.horizon]
        return Decision(actions, {"embed": embed_ms, "retrieve": (time.perf_counter() - started) * 1e3, "fetch_snippet": 0.0})
