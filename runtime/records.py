"""Step records for snippets: the next N actions of a matched step, from the lake (embedded default)
or from MongoDB, through one interface."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol

import numpy as np


class RecordStore(Protocol):
    def actions(self, dataset: str, episode_id: str, start: int, n: int) -> np.ndarray:
        """Actions [<= n, 7] of steps start, start+1, ... (fewer at the episode's end)."""


class LakeRecordStore:
    """Reads a version's `steps` table once per dataset and serves actions from memory."""

    def __init__(self, root: str, version: Optional[str] = None):
        self.root = root
        self.version = version
        self._episodes: dict[tuple[str, str], np.ndarray] = {}
        self._loaded: set[str] = set()

    def _load(self, dataset: str) -> None:
        import pyarrow.parquet as pq

        from catalog.versions import get_version
        from warehouse.lake import lake_dir

        v = get_version(self.root, self.version)
        parts = [pq.read_table(lake_dir(self.root) / f.path, columns=["episode_id", "step_id", "action"])
                 for f in v.files("steps") if f.dataset == dataset]
        for t in parts:
            eps = t.column("episode_id").to_pylist()
            steps = np.asarray(t.column("step_id").to_pylist())
            acts = np.asarray(t.column("action").to_pylist(), dtype=np.float32).reshape(-1, 7)
            order = np.lexsort((steps, np.asarray(eps, dtype=object).astype(str)))
            eps_sorted = [eps[i] for i in order]
            start = 0
            for i in range(1, len(order) + 1):
                if i == len(order) or eps_sorted[i] != eps_sorted[start]:
                    self._episodes[(dataset, eps_sorted[start])] = acts[order[start:i]]
                    start = i
        self._loaded.add(dataset)

    def actions(self, dataset: str, episode_id: str, start: int, n: int) -> np.ndarray:
        if dataset not in self._loaded:
            self._load(dataset)
        ep = self._episodes.get((dataset, episode_id))
        return np.zeros((0, 7), np.float32) if ep is None else ep[start : start + n]


class MongoRecordStore:
    def __init__(self, store):
        self.store = store

    def actions(self, dataset: str, episode_id: str, start: int, n: int) -> np.ndarray:
        return self.store.actions(dataset, episode_id, start, n)


@dataclass
class Snippet:
    actions: np.ndarray  # [<= n, 7]
    short: bool  # cut at the episode's end


def snippet(store: RecordStore, dataset: str, episode_id: str, step_id: int, n: int) -> Snippet:
    acts = store.actions(dataset, episode_id, step_id, n)
    return Snippet(acts, len(acts) < n)


def choose_actions(snippets: list[Snippet], scores: np.ndarray, n: int, choice: str = "best", weighted: bool = False) -> np.ndarray:
    """`best`: the top neighbour's N actions. `mean` (paper eq. 5): per step, the average over the
    neighbours whose snippet reaches that step; optionally weighted by similarity."""
    if not snippets:
        return np.zeros((0, 7), np.float32)
    if choice == "best":
        return snippets[0].actions
    out = []
    for j in range(n):
        rows = [(s.actions[j], w) for s, w in zip(snippets, scores) if len(s.actions) > j]
        if not rows:
            break
        a = np.stack([r[0] for r in rows]).astype(np.float64)
        w = np.asarray([max(float(r[1]), 0.0) for r in rows]) if weighted else np.ones(len(rows))
        w = w if w.sum() > 0 else np.ones(len(rows))
        out.append((a * w[:, None]).sum(0) / w.sum())
    return np.asarray(out, dtype=np.float32).reshape(-1, 7)
