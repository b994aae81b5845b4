"""Single-episode anchoring (the paper's Fig. 6): a contact-rich task, pushing a block to a target,
with no in-domain data in the memory; then one expert episode is appended and the same trial runs
again. Reported: the block's final distance to the target and the end-effector path's deviation from
the expert's, before and after the append.

Pushing needs contact: each 10 Hz action is executed as small kinematic arm moves interleaved with
physics steps, so the fingers push the (dynamic) block; everything stays deterministic by seed."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from runtime.sim import HZ, MAX_ACTIONS, TABLE_Z, VIEWS, PandaScene

PUSH_DATASET = "sim_panda_push"
BLOCK_HALF = 0.025
PUSH_Z = TABLE_Z + 0.03  # fingertip height while pushing
SAFE_Z = TABLE_Z + 0.13
BLOCK_START = (0.50, 0.0)
TARGET = (0.62, 0.0)
SUBSTEPS = 8


@dataclass
class PushConditions:
    block_xy: tuple[float, float] = BLOCK_START
    target_xy: tuple[float, float] = TARGET
    jitter: dict[str, tuple[float, ...]] = field(default_factory=dict)
    obj: str = "block"
    yaw: float = 0.0

    @staticmethod
    def test_draw(rng: np.random.Generator, jitter_m: float = 0.015) -> "PushConditions":
        """The demo's task with the block shifted up to 1 cm and the cameras jittered."""
        dx, dy = rng.uniform(-0.01, 0.01, 2)
        jitter = {v: tuple(float(x) for x in rng.uniform(-jitter_m, jitter_m, 6)) for v in VIEWS}
        return PushConditions((BLOCK_START[0] + float(dx), BLOCK_START[1] + float(dy)), TARGET, jitter)


class PushScene(PandaScene):
    """The reaching scene with a dynamic block and a target marker instead of an object."""

    def __init__(self, image_size: int = 128):
        super().__init__(image_size)
        self.p.changeDynamics(self.table, -1, mass=0, physicsClientId=self.cid)  # the table must not move
        self.block: Optional[int] = None
        self.marker: Optional[int] = None

    def reset(self, cond: PushConditions) -> np.ndarray:  # type: ignore[override]
        p = self.p
        for body in (self.block, self.marker):
            if body is not None:
                p.removeBody(body, physicsClientId=self.cid)
        half = [BLOCK_HALF] * 3
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=self.cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.95, 0.6, 0.1, 1], physicsClientId=self.cid)
        self.block = p.createMultiBody(0.2, col, vis, [cond.block_xy[0], cond.block_xy[1], TABLE_Z + BLOCK_HALF],
                                       physicsClientId=self.cid)
        p.changeDynamics(self.block, -1, lateralFriction=0.5, physicsClientId=self.cid)
        mvis = p.createVisualShape(p.GEOM_CYLINDER, radius=0.03, length=0.002, rgbaColor=[0.1, 0.8, 0.2, 1],
                                   physicsClientId=self.cid)
        self.marker = p.createMultiBody(0, -1, mvis, [cond.target_xy[0], cond.target_xy[1], TABLE_Z + 0.001],
                                        physicsClientId=self.cid)
        self.cond = cond  # cameras read its jitter
        for j, q in enumerate(self.rest):
            p.resetJointState(self.robot, j, q, physicsClientId=self.cid)
        PandaScene._move_to(self, np.array([0.40, 0.0, SAFE_Z + 0.1]))  # a teleport: no physics yet
        for _ in range(20):  # let the block settle
            p.stepSimulation(physicsClientId=self.cid)
        return self.ee.copy()

    def block_xy(self) -> np.ndarray:
        pos, _ = self.p.getBasePositionAndOrientation(self.block, physicsClientId=self.cid)
        return np.array(pos[:2])

    def goal(self) -> np.ndarray:
        return np.array([*self.cond.target_xy, TABLE_Z + BLOCK_HALF])

    def _move_to(self, target: np.ndarray) -> None:
        """A commanded move in small kinematic steps, each followed by physics, so contacts push."""
        start = self.ee.copy()
        for s in range(1, SUBSTEPS + 1):
            super()._move_to(start + (target - start) * s / SUBSTEPS)
            for _ in range(3):
                self.p.stepSimulation(physicsClientId=self.cid)


def expert_waypoints(cond: PushConditions) -> list[tuple[np.ndarray, float]]:
    """(waypoint, max step) of the scripted push: above the pre-push point, down, push, lift."""
    b, t = np.asarray(cond.block_xy), np.asarray(cond.target_xy)
    d = (t - b) / np.linalg.norm(t - b)
    pre = b - d * (BLOCK_HALF + 0.035)
    end = t - d * (BLOCK_HALF + 0.012)
    return [(np.array([*pre, SAFE_Z]), 0.04), (np.array([*pre, PUSH_Z]), 0.04), (np.array([*end, PUSH_Z]), 0.02),
            (np.array([*end, SAFE_Z]), 0.04)]


def expert_push_actions(scene: PushScene, cond: PushConditions) -> tuple[list[np.ndarray], list[dict[str, np.ndarray]], list[np.ndarray]]:
    """Run the expert; returns (actions, frames per step, ee path)."""
    ee = scene.reset(cond)
    actions, frames, path = [], [], [ee]
    for wp, step in expert_waypoints(cond):
        while np.linalg.norm(wp - ee) > 1e-3 and len(actions) < MAX_ACTIONS:
            frames.append({v: scene.render(v) for v in VIEWS})
            d = wp - ee
            a = d if np.linalg.norm(d) <= step else d * (step / np.linalg.norm(d))
            ee, _ = scene.step(a)
            actions.append(a)
            path.append(ee)
    for _ in range(3):
        frames.append({v: scene.render(v) for v in VIEWS})
        actions.append(np.zeros(3))
        path.append(ee)
    return actions, frames, path


def _fresh(image_size: int, fn):
    """Run fn on a new PushScene: contact caches carry over between resets, so each trial (and the
    demo) gets its own world and is reproducible bit for bit."""
    scene = PushScene(image_size)
    try:
        return fn(scene)
    finally:
        scene.close()


def write_push_demo(out, image_size: int = 128):
    """The single expert push episode as a tfds RLDS dataset (+ spec), for `rtcache append`."""
    import contextlib
    import io
    import json
    import shutil
    from pathlib import Path

    import tensorflow_datasets as tfds

    tfds.disable_progress_bar()

    from runtime.demos import DEMO_SPEC, DEMO_VERSION, _features, to_rlds_episode

    actions, frames, path = _fresh(image_size, lambda s: expert_push_actions(s, PushConditions()))
    ep = {"actions": np.asarray(actions), "frames": {v: [f[v] for f in frames] for v in VIEWS}, "positions": np.asarray(path)}
    example = to_rlds_episode(ep, "sim://push/block/000", "block")
    for s in example["steps"]:
        s["language_instruction"] = "push the block to the green target"
    out = Path(out)
    shutil.rmtree(out / PUSH_DATASET / DEMO_VERSION, ignore_errors=True)
    with contextlib.redirect_stdout(io.StringIO()):
        tfds.dataset_builders.store_as_tfds_dataset(
            name=PUSH_DATASET, version=DEMO_VERSION, features=_features(image_size), split_datasets={"train": [(0, example)]},
            data_dir=str(out), disable_shuffling=True, description="RT-Cache PyBullet Panda: one expert push.")
    spec = out / f"{PUSH_DATASET}.spec.json"
    spec.write_text(json.dumps({**DEMO_SPEC, "name": PUSH_DATASET, "notes": "one scripted push (anchoring)"}, indent=1))
    return out / PUSH_DATASET / DEMO_VERSION, spec


def run_push(scene: PushScene, controller, cond: PushConditions, view: str, reference: np.ndarray) -> dict:
    """One controlled push trial: block's final distance to target, path deviation from the expert."""
    from runtime.evaluate import path_metrics, rollout

    scene.reset(cond)
    r = rollout(scene, controller, view)
    length, dev = path_metrics(np.asarray(r.path), reference)
    dist = float(np.linalg.norm(scene.block_xy() - np.asarray(cond.target_xy)))
    start = float(np.linalg.norm(np.asarray(cond.block_xy) - np.asarray(cond.target_xy)))
    return {"block_to_target_m": round(dist, 4), "block_start_to_target_m": round(start, 4), "deviation_m": round(dev, 4),
            "path_length_m": round(length, 4), "steps": r.steps, "decisions": r.decisions, "stopped_out": r.stopped,
            "sim_time_s": round(r.steps / HZ, 2)}


def anchoring(root: str, cfg, views: Sequence[str], trials: int = 3) -> dict:
    """Before (push data hidden) and after (one expert push appended) for each view and trial."""
    from flows.append_episodes import append_episodes_flow
    from runtime.control import RTCacheController
    from runtime.evaluate import load_runtime, prepare_memory

    prepare_memory(root, cfg.encoder, cfg.model_dir, cfg.image_size)
    from pathlib import Path

    src, spec = write_push_demo(Path(root) / "sim" / "push", cfg.image_size)
    appended = append_episodes_flow(source=str(src), specs=[str(spec)], root=root, model_dir=cfg.model_dir, publish=False)
    results = []
    ref = np.asarray(_fresh(cfg.image_size, lambda s: expert_push_actions(s, PushConditions())[2]))
    for phase in ("before", "after"):
        memory, records, encoder = load_runtime(root, cfg)
        if phase == "before":
            memory.exclude_datasets({PUSH_DATASET})
        for view in views:
            ctrl = RTCacheController(memory, records, encoder, view, cfg.horizons[0], cfg.mode, cfg.m, cfg.k, cfg.choice, cfg.router)
            for t in range(trials):
                cond = PushConditions.test_draw(np.random.default_rng([cfg.seed, VIEWS.index(view), t, 7]))
                r = _fresh(cfg.image_size, lambda s: run_push(s, ctrl, cond, view, ref))
                results.append({"phase": phase, "view": view, "trial": t, **r})
    summary = []
    for phase in ("before", "after"):
        for view in list(views) + ["all"]:
            sel = [r for r in results if r["phase"] == phase and (view == "all" or r["view"] == view)]
            summary.append({"phase": phase, "view": view, "trials": len(sel),
                            "median_block_to_target_m": round(float(np.median([r["block_to_target_m"] for r in sel])), 4),
                            "median_deviation_m": round(float(np.median([r["deviation_m"] for r in sel])), 4)})
    return {"task": "push", "encoder": cfg.encoder, "horizon": cfg.horizons[0], "seed": cfg.seed,
            "appended_version": appended["version"], "start_distance_m": round(math.dist(BLOCK_START, TARGET), 4),
            "summary": summary, "trials": results}
