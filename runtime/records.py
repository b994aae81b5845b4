"""Step records for snippets: the next N actions of a matched step (and, for the image+state key, the
step's end-effector position), from the lake (embedded default) or from MongoDB, through one
interface."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol

import numpy as np

from schemas.errors import RTCacheError
from schemas.lake import ACTION_DIM, STATE_DIM

STEP_COLUMNS = ["episode_id", "step_id", "action", "state"]  # what a snippet and the state key read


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
        for f in lake_version.files("steps"):
            if f.dataset == dataset:
                self._add(dataset, pq.read_table(lake_dir(self.root) / f.path, columns=STEP_COLUMNS), f.path)
        self._loaded.add(dataset)

    def _add(self, dataset: str, table, source: str = "a steps table") -> None:
        """One steps file's episodes, each its actions (and positions) in step order: columnar, one
        sort, the episodes views of one array (per-row Python objects cost ~1.5 s for the 3M bench's
        474k-step dataset, inside the first whole search that named it)."""
        if table.num_rows == 0:
            return
        episodes = table.column("episode_id").combine_chunks().dictionary_encode()
        codes = episodes.indices.to_numpy(zero_copy_only=False)
        names = episodes.dictionary.to_pylist()
        order = np.lexsort((table.column("step_id").to_numpy(), codes))
        actions = table.column("action").combine_chunks()
        if actions.null_count:
            raise RTCacheError(f"{source}: {actions.null_count} steps have no action")
        acts = _fixed_rows(actions, ACTION_DIM, source, "action")[order]
        positions = _positions(table.column("state").combine_chunks(), source)
        positions = positions[order] if positions is not None else None
        grouped = codes[order]
        cuts = [0, *(np.flatnonzero(np.diff(grouped)) + 1).tolist(), len(order)]
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            key = (dataset, names[int(grouped[lo])])
            self._episodes[key] = acts[lo:hi]
            self._states[key] = positions[lo:hi] if positions is not None else None

    def actions(self, dataset: str, episode_id: str, start: int, n: int) -> np.ndarray:
        if dataset not in self._loaded:
            self._load(dataset)
        episode_actions = self._episodes.get((dataset, episode_id))
        return np.zeros((0, ACTION_DIM), np.float32) if episode_actions is None else episode_actions[start : start + n]

    def state(self, dataset: str, episode_id: str, step_id: int) -> Optional[np.ndarray]:
        if dataset not in self._loaded:
            self._load(dataset)
        positions = self._states.get((dataset, episode_id))
        if positions is None or not 0 <= step_id < len(positions) or np.isnan(positions[step_id]).any():
            return None
        return positions[step_id]


def _fixed_rows(column, width: int, source: str, name: str) -> np.ndarray:
    """A list column's present values as float32 rows [n present, width]; a row of another width is
    a clear error naming `source`."""
    import pyarrow.compute as pc

    lengths = np.asarray(pc.list_value_length(column).drop_null().to_numpy(zero_copy_only=False))
    if np.any(lengths != width):
        raise RTCacheError(f"{source}: a step's {name} has {int(lengths[lengths != width][0])} values, not {width}")
    return np.asarray(column.flatten().to_numpy(zero_copy_only=False), np.float32).reshape(-1, width)


def _positions(column, source: str) -> Optional[np.ndarray]:
    """A state column as float32 rows [n, STATE_DIM], NaN where a step has none; None when no step has one."""
    if column.null_count == len(column):
        return None
    out = np.full((len(column), STATE_DIM), np.nan, np.float32)
    out[np.asarray(column.is_valid().to_numpy(zero_copy_only=False), bool)] = _fixed_rows(column, STATE_DIM, source, "state")
    return out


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
