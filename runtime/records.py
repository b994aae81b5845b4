"""Step records for snippets: the next N actions of a matched step (and, for the image+state key, the
step's end-effector position), from the lake (embedded default) or from MongoDB, through one
interface."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol

import numpy as np


class RecordStore(Protocol):
    def actions(self, dataset: str, episode_id: str, start: int, n: int) -> np.ndarray:
        """Actions [<= n, 7] of steps start, start+1, ... (fewer at the episode's end)."""

    def state(self, dataset: str, episode_id: str, step_id: int) -> Optional[np.ndarray]:
        """The step's end-effector position [3] in its dataset's frame, or None (not recorded)."""


class LakeRecordStore:
    """Reads a version's `steps` table once per dataset and serves actions from memory."""

    def __init__(self, root: str, version: Optional[str] = None):
        self.root = root
        self.version = version
        self._episodes: dict[tuple[str, str], np.ndarray] = {}
        self._states: dict[tuple[str, str], Optional[np.ndarray]] = {}
        self._loaded: set[str] = set()

    def _load(self, dataset: str) -> None:
        import pyarrow.parquet as pq

        from catalog.versions import get_version
        from lake.files import lake_dir

        lake_version = get_version(self.root, self.version)
        parts = [
            pq.read_table(lake_dir(self.root) / f.path, columns=["episode_id", "step_id", "action", "state"])
            for f in lake_version.files("steps")
            if f.dataset == dataset
        ]
        for table in parts:
            eps = table.column("episode_id").to_pylist()
            steps = np.asarray(table.column("step_id").to_pylist())
            acts = np.asarray(table.column("action").to_pylist(), dtype=np.float32).reshape(-1, 7)
            states = table.column("state")
            has_state = states.null_count < len(states)
            positions = np.asarray([s if s is not None else [np.nan] * 3 for s in states.to_pylist()], np.float32).reshape(-1, 3)
            order = np.lexsort((steps, np.asarray(eps, dtype=object).astype(str)))
            eps_sorted = [eps[i] for i in order]
            start = 0
            for i in range(1, len(order) + 1):
                if i == len(order) or eps_sorted[i] != eps_sorted[start]:
                    key = (dataset, eps_sorted[start])
                    self._episodes[key] = acts[order[start:i]]
                    self._states[key] = positions[order[start:i]] if has_state else None
                    start = i
        self._loaded.add(dataset)

    def actions(self, dataset: str, episode_id: str, start: int, n: int) -> np.ndarray:
        if dataset not in self._loaded:
            self._load(dataset)
        episode_actions = self._episodes.get((dataset, episode_id))
        return np.zeros((0, 7), np.float32) if episode_actions is None else episode_actions[start : start + n]

    def state(self, dataset: str, episode_id: str, step_id: int) -> Optional[np.ndarray]:
        if dataset not in self._loaded:
            self._load(dataset)
        positions = self._states.get((dataset, episode_id))
        if positions is None or not 0 <= step_id < len(positions) or np.isnan(positions[step_id]).any():
            return None
        return positions[step_id]


class MongoRecordStore:
    def __init__(self, store):
        self.store = store

    def actions(self, dataset: str, episode_id: str, start: int, n: int) -> np.ndarray:
        return self.store.actions(dataset, episode_id, start, n)

    def state(self, dataset: str, episode_id: str, step_id: int) -> Optional[np.ndarray]:
        return None  # the published step documents carry actions only: such neighbours rank by image


@dataclass
class Snippet:
    actions: np.ndarray  # [<= n, 7]
    short: bool  # cut at the episode's end


def snippet(store: RecordStore, dataset: str, episode_id: str, step_id: int, n: int) -> Snippet:
    acts = store.actions(dataset, episode_id, step_id, n)
    return Snippet(acts, len(acts) < n)


def choose_actions(
    snippets: list[Snippet], scores: np.ndarray, n: int, choice: str = "best", weighted: bool = False
) -> np.ndarray:
    """`best`: the top neighbour's N actions. `mean` (paper eq. 5): per step, the average over the
    neighbours whose snippet reaches that step; optionally weighted by similarity."""
    if not snippets:
        return np.zeros((0, 7), np.float32)
    if choice == "best":
        return snippets[0].actions
    out = []
    for j in range(n):
        rows = [(s.actions[j], weights) for s, weights in zip(snippets, scores) if len(s.actions) > j]
        if not rows:
            break
        stacked = np.stack([r[0] for r in rows]).astype(np.float64)
        weights = np.asarray([max(float(r[1]), 0.0) for r in rows]) if weighted else np.ones(len(rows))
        weights = weights if weights.sum() > 0 else np.ones(len(rows))
        out.append((stacked * weights[:, None]).sum(0) / weights.sum())
    return np.asarray(out, dtype=np.float32).reshape(-1, 7)
