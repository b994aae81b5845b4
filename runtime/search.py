"""One retrieval: a camera frame -> embedding -> neighbours -> N-step snippets -> the chosen actions."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from runtime.memory import Memory
from runtime.records import RecordStore, choose_actions, snippet
from schemas.errors import RTCacheError


@dataclass(frozen=True)
class SearchParams:
    k: int = 50
    m: int = 3
    n: int = 3
    mode: str = "hierarchical"
    camera: Optional[str] = None  # None: any camera
    choice: str = "best"  # best | mean
    weighted: bool = False
    router: str = "subcentroid"  # subcentroid | calibrated | centroid (the paper's eq. 3): runtime/memory.py


def load_query_image(path: str) -> np.ndarray:
    """Any image PIL reads, as uint8 RGB; its size is left to the encoder's own preprocessing."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            return np.asarray(img.convert("RGB"))
    except FileNotFoundError:
        raise RTCacheError(f"{path}: query image not found") from None
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise RTCacheError(f"{path}: not a readable image ({str(exc).splitlines()[0]})") from None


def search_vector(memory: Memory, records: RecordStore, vector: np.ndarray, p: SearchParams, qdrant=None) -> dict[str, Any]:
    if p.k < 1 or p.m < 1 or p.n < 1:
        raise RTCacheError("--k, --m and --n must be at least 1")
    if p.choice not in ("best", "mean"):
        raise RTCacheError(f"unknown action choice {p.choice!r} (best or mean)")
    neighbours, timing = memory.search(vector, p.k, p.m, p.mode, p.camera, qdrant, p.router)
    if not neighbours:
        raise RTCacheError(f"no stored frames match (mode {p.mode}, camera {p.camera or 'any'})")
    t = time.perf_counter()
    snips = [snippet(records, nb.dataset, nb.episode_id, nb.step_id, p.n) for nb in neighbours]
    scores = np.asarray([nb.score for nb in neighbours])
    chosen = choose_actions(snips, scores, p.n, p.choice, p.weighted)
    timing["snippets"] = (time.perf_counter() - t) * 1e3
    return {
        "neighbours": [
            {"score": nb.score, "dataset": nb.dataset, "episode_id": nb.episode_id, "step_id": nb.step_id,
             "camera": nb.camera, "actions": s.actions.tolist(), "short": s.short}
            for nb, s in zip(neighbours, snips)
        ],
        "snippet": chosen.tolist(),
        "timing_ms": {k: round(v, 3) for k, v in timing.items()},
        "version": memory.version.id,
        "mode": p.mode,
    }
