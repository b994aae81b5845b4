"""What a controller's decision is: the actions to replay, the timings, and the stored steps they
came from. Its own module so that a robot's client (serve/client.py) builds the same objects as the
in-process controllers without importing the memory."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np


@dataclass
class Decision:
    actions: np.ndarray  # [n, 3] translations to replay
    timing_ms: dict[str, float]
    neighbours: list[Replayed] = field(default_factory=list)  # the neighbour whose actions were replayed
    confidence: Optional[dict] = None  # runtime/confidence.py Confidence.to_json(), for retrieval decisions
    abstained: bool = False  # below the confidence threshold: `actions` are the fallback's hold (or none: stop)
    fell_back: bool = False  # below the threshold and the actions came from the fallback controller (VINN)


@dataclass(frozen=True)
class Replayed:
    """The stored step a decision replayed from, and how it was ranked."""

    dataset: str
    episode_id: str
    step_id: int
    camera: str
    image_score: float
    state_distance_m: Optional[float] = None  # with the image+state key, when comparable
