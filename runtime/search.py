"""One retrieval: a camera frame -> embedding -> neighbours -> N-step snippets -> the chosen actions.

The `image+state` key (the paper's future work: proprioception in the key, the control loop
unchanged) re-ranks a larger pool of image candidates by cosine minus `state_weight` times the
distance between the query's and the candidate's end-effector positions. Positions are in each
dataset's own frame and units, so a distance is only taken within the query's dataset; candidates
from other datasets (or without recorded states) are charged the pool's mean distance, i.e. they
keep their image order among themselves."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from lake.threads import one_blas_thread
from runtime.confidence import MIN_CONFIDENCE, Confidence, agreement, margin, p_value
from runtime.memory import Memory, Neighbour
from runtime.records import RecordStore, choose_actions, snippet
from schemas import defaults
from schemas.errors import RTCacheError, check_choice


@dataclass(frozen=True)
class SearchParams:
    """What one search asks for; the defaults and their meaning are schemas/defaults.py's."""

    k: int = defaults.SEARCH_K
    m: int = defaults.SEARCH_M
    n: int = defaults.SEARCH_N
    mode: str = defaults.SEARCH_MODE
    camera: Optional[str] = None  # None: any camera
    choice: str = defaults.DEFAULT_CHOICE
    weighted: bool = False
    router: str = defaults.DEFAULT_ROUTER
    key: str = defaults.DEFAULT_KEY
    state_weight: float = defaults.STATE_WEIGHT
    min_confidence: float = MIN_CONFIDENCE  # below this calibrated margin a controller may fall back (runtime/confidence.py)


@dataclass(frozen=True)
class StateQuery:
    """The query's end-effector position, and the dataset whose frame it is in."""

    position: np.ndarray
    dataset: str


@dataclass(frozen=True)
class Ranked:
    neighbour: Neighbour
    key_score: float  # what the ranking used: the image score, or it minus the weighted state distance
    state_distance_m: Optional[float]  # None: not comparable (another dataset, or no state recorded)


def rank_by_state(neighbours: list[Neighbour], records: RecordStore, query: StateQuery, weight: float) -> list[Ranked]:
    """Candidates re-ranked by image score minus weight x state distance (ties: the image order)."""
    distances = []
    for nb in neighbours:
        stored = records.state(nb.dataset, nb.episode_id, nb.step_id) if nb.dataset == query.dataset else None
        distances.append(None if stored is None else float(np.linalg.norm(np.asarray(stored) - query.position)))
    known = [d for d in distances if d is not None]
    neutral = float(np.mean(known)) if known else 0.0
    ranked = [Ranked(nb, nb.score - weight * (neutral if d is None else d), d) for nb, d in zip(neighbours, distances)]
    order = sorted(range(len(ranked)), key=lambda i: (-ranked[i].key_score, i))
    return [ranked[i] for i in order]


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


@one_blas_thread()  # the whole decision on one BLAS thread (lake/threads.py)
def search_vector(
    memory: Memory,
    records: RecordStore,
    vector: np.ndarray,
    params: SearchParams,
    qdrant=None,
    state: Optional[StateQuery] = None,
) -> dict[str, Any]:
    if params.k < 1 or params.m < 1 or params.n < 1:
        raise RTCacheError("--k, --m and --n must be at least 1")
    check_choice("action choice", params.choice, defaults.CHOICES)
    check_choice("key", params.key, defaults.KEYS)
    if params.key == "image+state" and state is None:
        raise RTCacheError("--key image+state needs the query's end-effector position (--state x,y,z --state-dataset NAME)")
    with_state = params.key == "image+state"
    pool = params.k * defaults.STATE_POOL if with_state else params.k
    neighbours, timing = memory.search(vector, pool, params.m, params.mode, params.camera, qdrant, params.router)
    late = timing.pop("late_rows", None)  # a count, not a stage's ms: the result's own field
    if not neighbours:
        raise RTCacheError(f"no stored frames match (mode {params.mode}, camera {params.camera or 'any'})")
    started = time.perf_counter()
    if with_state:
        ranked = rank_by_state(neighbours, records, state, params.state_weight)[: params.k]
        timing["state_rank"] = (time.perf_counter() - started) * 1e3
        started = time.perf_counter()
    else:
        ranked = [Ranked(nb, nb.score, None) for nb in neighbours]
    snips = [snippet(records, r.neighbour.dataset, r.neighbour.episode_id, r.neighbour.step_id, params.n) for r in ranked]
    scores = np.asarray([r.key_score for r in ranked])
    chosen = choose_actions(snips, scores, params.n, params.choice, params.weighted)
    timing["snippets"] = (time.perf_counter() - started) * 1e3
    started = time.perf_counter()
    confidence = decision_confidence(memory, vector, neighbours, ranked[0].neighbour, [s.actions for s in snips], chosen, params)
    timing["confidence"] = (time.perf_counter() - started) * 1e3
    return {
        "neighbours": [
            {
                "score": r.neighbour.score,
                "dataset": r.neighbour.dataset,
                "episode_id": r.neighbour.episode_id,
                "step_id": r.neighbour.step_id,
                "camera": r.neighbour.camera,
                "actions": s.actions.tolist(),
                "short": s.short,
                **({"key_score": r.key_score, "state_distance_m": r.state_distance_m} if with_state else {}),
            }
            for r, s in zip(ranked, snips)
        ],
        "snippet": chosen.tolist(),
        "timing_ms": {name: round(ms, 3) for name, ms in timing.items()},
        **({"late_rows": int(late)} if late is not None else {}),
        "version": memory.version.id,
        "mode": params.mode,
        "key": params.key,
        "confidence": confidence.to_json(),
    }


def decision_confidence(
    memory: Memory, vector: np.ndarray, neighbours: list[Neighbour], top: Neighbour, snips, chosen, params: SearchParams
) -> Confidence:
    """The calibrated confidence of acting on this retrieval (runtime/confidence.py). The best score
    in the top match's partition: a filtered, exact or Qdrant search already ranked all its frames,
    so it is the best of the neighbours found there; a hierarchical one ranked a sample, so the
    partition is probed (all frames, as the calibration saw them)."""
    if params.mode == "hierarchical":
        score = float(memory.partition_best(vector, top.dataset, top.camera))
    else:
        score = max(float(n.score) for n in neighbours if (n.dataset, n.camera) == (top.dataset, top.camera))
    calibration = memory.calibration(top.dataset, top.camera)
    found = margin(calibration, score)
    return Confidence(
        round(score, 6),
        None if found is None else round(found, 4),
        p_value(calibration, score),
        round(agreement(snips, chosen), 6),
        params.min_confidence,
        top.dataset,
        top.camera,
    )
