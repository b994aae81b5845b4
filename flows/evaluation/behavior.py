"""The Behavior Retrieval baseline's data and cache: its training set read from the evaluation's
memory, its policy trained once per (memory version, encoder, view, params) and kept under ROOT.

- Task demos: the reach demos' steps of the active view, each with its frame's embedding (the
  controllers' shared encoder), its recorded end-effector position and the next translations.
- Prior set: every other dataset of the memory but the sim's own (the Open-X fixtures), every
  camera, steps joined to the embedding of the frame they show (`frame_step`). These datasets
  record no end-effector state, so the position stands in as the sum of the unified translations
  since the episode's first step: the end effector's displacement from where the episode started,
  in metres, which is what the demos' position relative to their start pose is too (the unified
  action is an end-effector delta in every dataset, so the integration means the same everywhere).
- Cache: ROOT/sim/br/<version>/<encoder>/<view>-<params key>/ holds `policy.npz` (runtime/behavior.py)
  and `budget.json` (what training cost). A rerun on the same memory loads it; an append makes a new
  version and so a new policy. Written to a temporary folder and renamed: never half a policy."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from schemas.errors import RTCacheError
from schemas.names import check_name
from sim.demos import DEMO_DATASET
from transforms.behavior import ACTION_SCALE, POSITION_SCALE, BRParams, BRTrainingSet

BR_PARAMS = BRParams()  # chosen on the tuning seed (README: the BR baseline)


def _future(actions: np.ndarray, t: int, n: int) -> np.ndarray:
    out = np.zeros((n, 3), np.float32)
    part = actions[t : t + n]
    out[: len(part)] = part
    return out.reshape(-1) / ACTION_SCALE


def episode_samples(actions: np.ndarray, positions: np.ndarray, vectors: np.ndarray, params: BRParams):
    """(pairs, inputs, targets) of one episode: positions relative to the start (metres)."""
    unit = vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-12)
    pos = positions / POSITION_SCALE
    pairs = np.stack([np.concatenate([pos[t], _future(actions, t, params.chunk)]) for t in range(len(actions))])
    targets = np.stack([_future(actions, t, params.horizon) for t in range(len(actions))])
    return pairs, np.concatenate([unit, pos], axis=1), targets


def _query(con, encoder: str, where: str, args: list) -> list:
    return con.execute(
        f"""SELECT s.dataset, e.camera, s.episode_id, s.step_id, s.action, s.state, e.vector
            FROM steps s JOIN embeddings e
              ON e.dataset = s.dataset AND e.episode_id = s.episode_id AND e.step_id = s.frame_step
            WHERE e.encoder = ? AND {where}
            ORDER BY s.dataset, e.camera, s.episode_id, s.step_id""",
        [encoder, *args],
    ).fetchall()


def _episodes(rows: list):
    """Rows grouped by (dataset, camera, episode), in order."""
    groups: dict[tuple, list] = {}
    for row in rows:
        groups.setdefault(row[:3], []).append(row)
    return list(groups.values())


def training_set(root: str, version: str, encoder: str, view: str, excluded: tuple[str, ...], params: BRParams):
    """The demos of `view` and the prior set (every dataset not in `excluded`), and the demos'
    start position (the policy's origin)."""
    from catalog.duck import connect

    con, _ = connect(root, version)
    try:
        demo_rows = _query(con, encoder, "s.dataset = ? AND e.camera = ?", [DEMO_DATASET, view])
        marks = ", ".join("?" for _ in excluded)
        prior_rows = _query(con, encoder, f"s.dataset NOT IN ({marks})", list(excluded))
    finally:
        con.close()
    if not demo_rows:
        raise RTCacheError(f"no {view} frames of {DEMO_DATASET} embedded with {encoder}: BR has no demos to clone")
    demos = _episodes(demo_rows)
    if any(ep[0][5] is None for ep in demos):
        raise RTCacheError(f"{DEMO_DATASET} records no end-effector state: BR needs it")
    origin = np.mean([np.asarray(ep[0][5][:3], np.float64) for ep in demos], axis=0)
    demo_parts = [
        episode_samples(
            np.asarray([r[4][:3] for r in ep], np.float32),
            np.asarray([r[5][:3] for r in ep], np.float32) - origin.astype(np.float32),
            np.asarray([r[6] for r in ep], np.float32),
            params,
        )
        for ep in demos
    ]
    prior_parts = []
    for ep in _episodes(prior_rows):
        actions = np.asarray([r[4][:3] for r in ep], np.float32)
        positions = np.concatenate([np.zeros((1, 3), np.float32), np.cumsum(actions, axis=0)[:-1]])
        prior_parts.append(episode_samples(actions, positions, np.asarray([r[6] for r in ep], np.float32), params))
    if not prior_parts:
        raise RTCacheError("the memory holds no prior data for BR to retrieve from")
    stack = lambda parts, i: np.concatenate([p[i] for p in parts]).astype(np.float32)  # noqa: E731
    data = BRTrainingSet(*(stack(demo_parts, i) for i in range(3)), *(stack(prior_parts, i) for i in range(3)))
    return data, origin


def policy_dir(root: str, version: str, encoder: str, view: str, params: BRParams) -> Path:
    return (
        Path(root)
        / "sim"
        / "br"
        / check_name("version", version)
        / check_name("encoder", encoder)
        / f"{check_name('view', view)}-{params.key()}"
    )


def br_policy(
    root: str, version: str, encoder: str, view: str, excluded: tuple[str, ...], params: BRParams = BR_PARAMS
) -> tuple[str, dict[str, Any]]:
    """(policy file, budget): the cached policy of this memory version, encoder and view, or a new
    one trained now (and cached)."""
    from runtime.behavior import BCPolicy
    from transforms.behavior import train_behavior_retrieval

    out = policy_dir(root, version, encoder, view, params)
    if (out / "policy.npz").is_file() and (out / "budget.json").is_file():
        return str(out / "policy.npz"), {**json.loads((out / "budget.json").read_text()), "cached": True}
    data, origin = training_set(root, version, encoder, view, excluded, params)
    layers, budget = train_behavior_retrieval(data, params)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=out.parent))
    try:
        BCPolicy(layers, origin, POSITION_SCALE, ACTION_SCALE, params.horizon).save(tmp / "policy.npz")
        budget = {**budget, "policy_bytes": (tmp / "policy.npz").stat().st_size, "params": params.__dict__, "version": version}
        (tmp / "budget.json").write_text(json.dumps(budget, indent=1, sort_keys=True) + "\n")
        os.replace(tmp, out)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if not (out / "policy.npz").is_file():  # a concurrent run may have put the same policy there first
            raise
    return str(out / "policy.npz"), {**budget, "cached": False}
