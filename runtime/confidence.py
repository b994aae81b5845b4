"""How sure one retrieval is that the memory holds something close: a calibrated confidence per
decision, and what a controller does below its threshold (the paper's future work).

Calibration (computed by the index stage, one `.calib.npy` beside each ANN segment: lake/ann.py
`calibration_scores`): for up to 256 seeded frames of a (dataset, camera), the best cosine to a frame
of another episode of the same partition: how close a *new* episode of that data comes to the
stored ones. A query's best score in the partition of its top match is then set against them:

- `margin` (the default measure): (score - lowest) / (median - lowest) of the calibration scores.
  1 is a typical held-out in-domain frame, 0 the worst one, below 0 lower than every held-out frame
  (margin < 0 is the conformal test at level 1 / (n + 1)). The controller acts when the margin is at
  least `min_confidence` (schemas/defaults.py MIN_CONFIDENCE, chosen on the tuning seed).
- `p_value`: the conformal p-value (1 + #{calibration <= score}) / (n + 1). Exact, but its
  resolution is 1 / (n + 1): a dataset of a few short episodes cannot say "far below" from "just
  below", which is why it is not the default (measured: README).
- `score`: the raw best cosine (not comparable across encoders or datasets), and `agreement`: minus
  the mean distance of the top-K snippets' first translations to the chosen one's.

The best score is taken in the top match's whole partition (its segments' probe, or an exact scan of
a small one), not in the sampled local index a hierarchical search ranks: the calibration is over
all frames, so the query's score must be too. bench/sim_fallback.py measures each measure's ROC AUC
between the sim's in-domain (few-shot, paper) and out-of-domain (zero-shot) decisions."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Optional

import numpy as np

from schemas.defaults import FALLBACKS, MIN_CONFIDENCE
from schemas.errors import RTCacheError, check_choice

__all__ = ["FALLBACKS", "MIN_CONFIDENCE", "Confidence", "margin", "p_value", "agreement", "check_fallback", "roc_auc"]


@dataclass(frozen=True)
class Confidence:
    score: float  # the best cosine in the top match's (dataset, camera)
    margin: Optional[float]  # None: that partition has no calibration (one episode, or an old index)
    p_value: Optional[float]
    agreement: float
    min_confidence: float
    dataset: str
    camera: str

    @property
    def above(self) -> bool:
        """Whether to act: the margin reaches min_confidence (an uncalibrated partition never does)."""
        return self.margin is not None and self.margin >= self.min_confidence

    def to_json(self) -> dict:
        return {**asdict(self), "above": self.above}


def margin(calibration: Optional[np.ndarray], score: float) -> Optional[float]:
    """(score - lowest) / (median - lowest) of sorted calibration scores; None without any."""
    if calibration is None or len(calibration) == 0:
        return None
    low, mid = float(calibration[0]), float(np.median(calibration))
    return (score - low) / max(mid - low, MIN_SPREAD)


MIN_SPREAD = 1e-3  # a partition whose held-out frames all score alike: a margin in thousandths of a cosine


def p_value(calibration: Optional[np.ndarray], score: float) -> Optional[float]:
    """Conformal p-value of `score` against sorted calibration scores; None without any."""
    if calibration is None or len(calibration) == 0:
        return None
    below = int(np.searchsorted(calibration, score, side="right"))
    return (1 + below) / (len(calibration) + 1)


def agreement(snippets: list[np.ndarray], chosen: np.ndarray) -> float:
    """Minus the mean distance of each snippet's first translation to the chosen one's (0: all agree).
    The first rows' translations are sliced, then converted once (a float64 copy of each whole
    snippet first cost ~70 us of a 50-neighbour search)."""
    firsts = np.array([np.asarray(s)[0, :3] for s in snippets if len(s)], np.float64)
    if len(firsts) == 0 or len(chosen) == 0:
        return 0.0
    return -float(np.linalg.norm(firsts - np.asarray(chosen, np.float64)[0, :3], axis=1).mean())


def check_fallback(fallback: str, min_confidence: float) -> None:
    check_choice("fallback", fallback, FALLBACKS)
    if not np.isfinite(min_confidence):
        raise RTCacheError(f"--min-confidence must be a finite number (got {min_confidence})")


def roc_auc(positive: list[float], negative: list[float]) -> Optional[float]:
    """P(a positive scores above a negative), ties counted half (the Mann-Whitney U statistic)."""
    if not positive or not negative:
        return None
    pos, neg = np.asarray(positive, np.float64), np.asarray(negative, np.float64)
    order = np.sort(neg)
    below = np.searchsorted(order, pos, side="left")
    ties = np.searchsorted(order, pos, side="right") - below
    return float((below + 0.5 * ties).sum() / (len(pos) * len(neg)))
