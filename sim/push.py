"""Single-episode anchoring (the paper's Fig. 6): a contact-rich task, pushing a block to a target,
with no in-domain data in the memory; then one expert episode is appended and the same trial runs
again. Reported: the block's final distance to the target and the end-effector path's deviation from
the expert's, before and after the append.

Pushing needs contact: each 10 Hz action is executed as small kinematic arm moves interleaved with
physics steps, so the fingers push the (dynamic) block; everything stays deterministic by seed."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from sim.rollout import path_metrics, rollout
from sim.scene import CAMERAS, HZ, MAX_ACTIONS, TABLE_Z, VIEWS, PandaScene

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
        jitter = {v: tuple(float(x) for x in rng.uniform(-jitter_m, jitter_m, 6)) for v in CAMERAS}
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
        self.block = p.createMultiBody(
            0.2, col, vis, [cond.block_xy[0], cond.block_xy[1], TABLE_Z + BLOCK_HALF], physicsClientId=self.cid
        )
        p.changeDynamics(self.block, -1, lateralFriction=0.5, physicsClientId=self.cid)
        mvis = p.createVisualShape(
            p.GEOM_CYLINDER, radius=0.03, length=0.002, rgbaColor=[0.1, 0.8, 0.2, 1], physicsClientId=self.cid
        )
        self.marker = p.createMultiBody(
            0, -1, mvis, [cond.target_xy[0], cond.target_xy[1], TABLE_Z + 0.001], physicsClientId=self.cid
        )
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
        for substep in range(1, SUBSTEPS + 1):
            super()._move_to(start + (target - start) * substep / SUBSTEPS)
            for _ in range(3):
                self.p.stepSimulation(physicsClientId=self.cid)


def expert_waypoints(cond: PushConditions) -> list[tuple[np.ndarray, float]]:
    """(waypoint, max step) of the scripted push: above the pre-push point, down, push, lift."""
    block, target = np.asarray(cond.block_xy), np.asarray(cond.target_xy)
    direction = (target - block) / np.linalg.norm(target - block)
    pre = block - direction * (BLOCK_HALF + 0.035)
    end = target - direction * (BLOCK_HALF + 0.012)
    return [
        (np.array([*pre, SAFE_Z]), 0.04),
        (np.array([*pre, PUSH_Z]), 0.04),
        (np.array([*end, PUSH_Z]), 0.02),
        (np.array([*end, SAFE_Z]), 0.04),
    ]


def expert_push_actions(
    scene: PushScene, cond: PushConditions
) -> tuple[list[np.ndarray], list[dict[str, np.ndarray]], list[np.ndarray]]:
    """Run the expert; returns (actions, frames per step, ee path)."""
    ee = scene.reset(cond)
    actions, frames, path = [], [], [ee]
    for waypoint, step in expert_waypoints(cond):
        while np.linalg.norm(waypoint - ee) > 1e-3 and len(actions) < MAX_ACTIONS:
            frames.append({v: scene.render(v) for v in VIEWS})
            delta = waypoint - ee
            action = delta if np.linalg.norm(delta) <= step else delta * (step / np.linalg.norm(delta))
            ee, _ = scene.step(action)
            actions.append(action)
            path.append(ee)
    for _ in range(3):
        frames.append({v: scene.render(v) for v in VIEWS})
        actions.append(np.zeros(3))
        path.append(ee)
    return actions, frames, path


def in_fresh_push_scene(image_size: int, fn):
    """Run fn on a new PushScene: contact caches carry over between resets, so each trial (and the
    demo) gets its own world and is reproducible bit for bit."""
    scene = PushScene(image_size)
    try:
        return fn(scene)
    finally:
        scene.close()


def run_push(scene: PushScene, controller, cond: PushConditions, view: str, reference: np.ndarray) -> dict:
    """One controlled push trial: block's final distance to target, path deviation from the expert."""
    scene.reset(cond)
    result = rollout(scene, controller, view)
    length, dev = path_metrics(np.asarray(result.path), reference)
    dist = float(np.linalg.norm(scene.block_xy() - np.asarray(cond.target_xy)))
    start = float(np.linalg.norm(np.asarray(cond.block_xy) - np.asarray(cond.target_xy)))
    return {
        "block_to_target_m": round(dist, 4),
        "block_start_to_target_m": round(start, 4),
        "deviation_m": round(dev, 4),
        "path_length_m": round(length, 4),
        "steps": result.steps,
        "decisions": result.decisions,
        "stopped_out": result.stopped,
        "sim_time_s": round(result.steps / HZ, 2),
    }
