"""A simulated Franka Panda reaching task in PyBullet (DIRECT mode, CPU TinyRenderer).

The scene: the Panda from `pybullet_data` with a low-poly visual (its collision meshes, ~4x cheaper
to render than the stock visual meshes), a table, one object (bottle: primitives; mug:
`objects/mug.urdf`; bowl: a mesh of revolution written on first use), three cameras (`wrist` on the
hand, `side` and `front` third-person), 128 px by default. Two more views re-aim the fixed
third-person cameras at the hand (`side_hand`, `front_hand`: the same eye, a narrower field of view
centred below the end effector), which is what cropping a calibrated fixed camera's frame around the
arm's projected position gives (a rotation about the eye is a homography of the image): the arm
stays at the centre, so what changes between frames is where the object is relative to the hand.
Control is 10 Hz: an action is a 3-D end-effector translation applied through inverse kinematics
(orientation held, pointing down).
Kinematic control (joints set to the IK solution) keeps runs fast and bit-reproducible by seed."""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from schemas.errors import check_choice

CAMERAS = ("wrist", "side", "front")  # the physical cameras (each trial jitters their poses)


@dataclass(frozen=True)
class HandView:
    """A fixed camera re-aimed at the hand: its eye, this field of view (the fixed cameras':
    CAMERA_FOV_DEG), looking this far below the end effector (where the object is)."""

    camera: str
    fov_deg: float
    aim_below_m: float


CAMERA_FOV_DEG = 60.0
HAND_VIEWS = {"side_hand": HandView("side", 40.0, 0.10), "front_hand": HandView("front", 30.0, 0.10)}
VIEWS = CAMERAS + tuple(HAND_VIEWS)
OBJECTS = ("bottle", "mug", "bowl")
HZ = 10.0
MAX_ACTIONS = 30
TABLE_Z = 0.625
START_EE = np.array([0.40, 0.0, TABLE_Z + 0.33])
# where objects are placed (test placements are uniform in it; demos use a 3x3 grid inside it)
PLACE_LOW, PLACE_HIGH = np.array([0.48, -0.14]), np.array([0.66, 0.14])
# the allowed end-effector box: leaving it stops the controller (the command is not executed)
WORK_LOW, WORK_HIGH = np.array([0.25, -0.35, TABLE_Z + 0.02]), np.array([0.85, 0.35, TABLE_Z + 0.50])
MAX_STEP_M = 0.04  # the expert's (and any replayed) per-step translation is clipped to this


def camera_of(view: str) -> str:
    """The physical camera a view is rendered from (a hand view's fixed camera, else the view)."""
    return HAND_VIEWS[view].camera if view in HAND_VIEWS else view


def camera_index(view: str) -> int:
    """The physical camera's index, which seeds a trial's conditions: a hand view and its fixed
    camera get the same ones (a paired comparison)."""
    return CAMERAS.index(camera_of(view))


@dataclass(frozen=True)
class ObjectSpec:
    name: str
    rgba: tuple[float, float, float, float]
    grasp_height: float  # grasp point above the table, m
    radius: float  # graspable region radius around the grasp point, m


OBJECT_SPECS = {
    "bottle": ObjectSpec("bottle", (0.15, 0.65, 0.2, 1.0), 0.22, 0.035),
    "mug": ObjectSpec("mug", (0.85, 0.15, 0.1, 1.0), 0.13, 0.035),
    "bowl": ObjectSpec("bowl", (0.15, 0.3, 0.9, 1.0), 0.10, 0.035),
}


@dataclass
class Conditions:
    """One trial's conditions: where the object stands, its yaw, and camera jitter (m)."""

    obj: str
    xy: tuple[float, float]
    yaw: float = 0.0
    jitter: dict[str, tuple[float, ...]] = field(default_factory=dict)  # per camera (CAMERAS)

    @staticmethod
    def demo_grid(obj: str) -> list["Conditions"]:
        """The demonstrations' 3x3 placement grid (no yaw, no jitter)."""
        xs = np.linspace(PLACE_LOW[0] + 0.02, PLACE_HIGH[0] - 0.02, 3)
        ys = np.linspace(PLACE_LOW[1] + 0.02, PLACE_HIGH[1] - 0.02, 3)
        return [Conditions(obj, (float(x), float(y))) for x in xs for y in ys]

    @staticmethod
    def near(spot: "Conditions", rng: np.random.Generator, offset_m: float, jitter_m: float = 0.015) -> "Conditions":
        """A placement re-set by hand at `spot`: up to `offset_m` off on each axis (kept on the
        placement area), random yaw, small random camera pose jitter."""
        xy = np.clip(np.asarray(spot.xy) + rng.uniform(-offset_m, offset_m, 2), PLACE_LOW, PLACE_HIGH)
        yaw = float(rng.uniform(-math.pi, math.pi))
        jitter = {v: tuple(float(x) for x in rng.uniform(-jitter_m, jitter_m, 6)) for v in CAMERAS}
        return Conditions(spot.obj, (float(xy[0]), float(xy[1])), yaw, jitter)

    @staticmethod
    def test_draw(obj: str, rng: np.random.Generator, jitter_m: float = 0.015) -> "Conditions":
        """Test conditions: uniform placement, random yaw, small random camera pose jitter."""
        xy = rng.uniform(PLACE_LOW, PLACE_HIGH)
        yaw = float(rng.uniform(-math.pi, math.pi))
        jitter = {v: tuple(float(x) for x in rng.uniform(-jitter_m, jitter_m, 6)) for v in CAMERAS}
        return Conditions(obj, (float(xy[0]), float(xy[1])), yaw, jitter)


@contextlib.contextmanager
def _quiet_stdout():
    """pybullet's C code prints its build time (on stderr, at import) and argv (on stdout, at connect):
    keep `--json` output and the user's terminal clean. Both descriptors are silenced meanwhile."""
    import sys

    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in saved:
            os.dup2(devnull, fd)
        yield
    finally:
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)


def _asset_dir() -> Path:
    assets = Path(os.environ.get("RTCACHE_SIM_ASSETS") or Path(tempfile.gettempdir()) / "rtcache-sim-assets-v1")
    assets.mkdir(parents=True, exist_ok=True)
    return assets


def low_poly_panda_urdf() -> str:
    """The stock Panda URDF with its collision meshes as the visual meshes (absolute paths).

    The file is named by the hash of its text, which holds the absolute path of this interpreter's
    `pybullet_data`: a URDF written for another environment (a removed venv, another clone) is never
    picked up, since its meshes may be gone."""
    import pybullet_data

    data = Path(pybullet_data.getDataPath()) / "franka_panda"
    text = (data / "panda.urdf").read_text()
    text = text.replace("package://meshes/visual/", f"{data}/meshes/collision/")
    text = text.replace("package://meshes/collision/", f"{data}/meshes/collision/")
    out = _asset_dir() / f"panda_lowpoly-{hashlib.sha256(text.encode()).hexdigest()[:16]}.urdf"
    if not out.exists():
        tmp = out.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(text)
        os.replace(tmp, out)
    return str(out)


def bowl_mesh() -> str:
    """A bowl as a mesh of revolution (outer wall, rim, inner wall), written as OBJ once."""
    out = _asset_dir() / "bowl.obj"
    if out.exists():
        return str(out)
    profile = [
        (0.035, 0.0),
        (0.06, 0.02),
        (0.075, 0.05),
        (0.078, 0.055),
        (0.07, 0.055),
        (0.055, 0.025),
        (0.03, 0.008),
        (0.0, 0.008),
    ]
    seg = 24
    verts, faces = [], []
    for r, z in profile:
        for k in range(seg):
            a = 2 * math.pi * k / seg
            verts.append((r * math.cos(a), r * math.sin(a), z))
    verts.append((0.0, 0.0, 0.0))
    for i in range(len(profile) - 1):
        for k in range(seg):
            a, b = i * seg + k, i * seg + (k + 1) % seg
            c, d = a + seg, b + seg
            faces += [(a, b, d), (a, d, c)]
    bottom = len(verts) - 1
    faces += [(bottom, (k + 1) % seg, k) for k in range(seg)]
    lines = [f"v {x:.5f} {y:.5f} {z:.5f}" for x, y, z in verts] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    tmp = out.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, out)
    return str(out)


class PandaScene:
    """One PyBullet world: Panda, table, one object, three cameras (and the two hand views of two of them)."""

    EE_LINK = 11  # panda_grasptarget
    ARM_JOINTS = 7

    def __init__(self, image_size: int = 128):
        with _quiet_stdout():
            import pybullet as p
            import pybullet_data

            self.cid = p.connect(p.DIRECT)
        self.p = p
        self.size = image_size
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.cid)
        p.setGravity(0, 0, -9.81, physicsClientId=self.cid)
        p.loadURDF("plane.urdf", physicsClientId=self.cid)
        self.table = p.loadURDF("table/table.urdf", [0.55, 0, 0], physicsClientId=self.cid)
        self.robot = p.loadURDF(low_poly_panda_urdf(), [0, 0, TABLE_Z], useFixedBase=True, physicsClientId=self.cid)
        for link in range(-1, p.getNumJoints(self.robot, physicsClientId=self.cid)):
            shade = 0.92 if link % 2 else 0.75
            p.changeVisualShape(self.robot, link, rgbaColor=[shade, shade, shade, 1], physicsClientId=self.cid)
        self.down = p.getQuaternionFromEuler([math.pi, 0, 0])
        self.obj_id: Optional[int] = None
        self.cond: Optional[Conditions] = None
        fov = {v: HAND_VIEWS[v].fov_deg if v in HAND_VIEWS else CAMERA_FOV_DEG for v in VIEWS}
        self.projections = {v: p.computeProjectionMatrixFOV(fov[v], 1.0, 0.02, 3.0) for v in VIEWS}
        self.rest = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.79]
        self.ee = START_EE.copy()

    def close(self) -> None:
        if self.cid is not None:
            self.p.disconnect(self.cid)
            self.cid = None

    # --- episode ----------------------------------------------------------------------------
    def reset(self, cond: Conditions) -> np.ndarray:
        p = self.p
        check_choice("object", cond.obj, OBJECTS)
        if self.obj_id is not None:
            p.removeBody(self.obj_id, physicsClientId=self.cid)
        spec = OBJECT_SPECS[cond.obj]
        pos = [cond.xy[0], cond.xy[1], TABLE_Z]
        orn = p.getQuaternionFromEuler([0, 0, cond.yaw])
        if cond.obj == "mug":
            self.obj_id = p.loadURDF(
                "objects/mug.urdf",
                [pos[0], pos[1], TABLE_Z + 0.0],
                orn,
                useFixedBase=True,
                globalScaling=1.4,
                physicsClientId=self.cid,
            )
            p.changeVisualShape(self.obj_id, -1, rgbaColor=list(spec.rgba), physicsClientId=self.cid)
        elif cond.obj == "bottle":
            vis = p.createVisualShapeArray(
                shapeTypes=[p.GEOM_CYLINDER, p.GEOM_CYLINDER, p.GEOM_BOX],
                radii=[0.032, 0.013, 0],
                lengths=[0.15, 0.06, 0],
                halfExtents=[[0, 0, 0], [0, 0, 0], [0.034, 0.006, 0.02]],
                visualFramePositions=[[0, 0, 0.075], [0, 0, 0.18], [0, 0.03, 0.08]],
                rgbaColors=[list(spec.rgba), list(spec.rgba), [0.95, 0.95, 0.95, 1]],
                physicsClientId=self.cid,
            )
            self.obj_id = p.createMultiBody(0, -1, vis, pos, orn, physicsClientId=self.cid)
        else:
            vis = p.createVisualShape(
                p.GEOM_MESH, fileName=bowl_mesh(), meshScale=[1.2, 1.2, 1.2], rgbaColor=list(spec.rgba), physicsClientId=self.cid
            )
            self.obj_id = p.createMultiBody(0, -1, vis, pos, orn, physicsClientId=self.cid)
        self.cond = cond
        for j, q in enumerate(self.rest):
            p.resetJointState(self.robot, j, q, physicsClientId=self.cid)
        self.ee = START_EE.copy()
        self._move_to(self.ee)
        return self.ee.copy()

    def goal(self) -> np.ndarray:
        spec = OBJECT_SPECS[self.cond.obj]
        return np.array([self.cond.xy[0], self.cond.xy[1], TABLE_Z + spec.grasp_height])

    def _move_to(self, target: np.ndarray) -> None:
        p = self.p
        joints = p.calculateInverseKinematics(
            self.robot,
            self.EE_LINK,
            target.tolist(),
            self.down,
            maxNumIterations=60,
            residualThreshold=1e-5,
            physicsClientId=self.cid,
        )
        for j in range(self.ARM_JOINTS):
            p.resetJointState(self.robot, j, joints[j], physicsClientId=self.cid)
        state = p.getLinkState(self.robot, self.EE_LINK, computeForwardKinematics=True, physicsClientId=self.cid)
        self.ee = np.array(state[4])

    def step(self, delta: np.ndarray) -> tuple[np.ndarray, bool]:
        """Apply one 3-D translation (clipped to MAX_STEP_M); returns (ee, stopped). A command that
        would leave the workspace box is not executed: the controller is stopped."""
        delta = np.asarray(delta, np.float64)[:3]
        n = np.linalg.norm(delta)
        if n > MAX_STEP_M:
            delta = delta * (MAX_STEP_M / n)
        target = self.ee + delta
        if np.any(target < WORK_LOW) or np.any(target > WORK_HIGH):
            return self.ee.copy(), True
        self._move_to(target)
        return self.ee.copy(), False

    # --- cameras ----------------------------------------------------------------------------
    def camera_pose(self, view: str) -> tuple[list, list, list]:
        check_choice("view", view, VIEWS)
        camera = camera_of(view)
        j = np.asarray(self.cond.jitter.get(camera, (0,) * 6) if self.cond else (0,) * 6)
        if view in HAND_VIEWS:
            eye, _, up = self.camera_pose(camera)
            target = self.ee + np.array([0.0, 0.0, -HAND_VIEWS[view].aim_below_m]) + j[3:]
            return eye, target.tolist(), up
        if view == "wrist":
            # on the hand, in front of the fingers, looking down: the object stays in view to the end
            eye = self.ee + np.array([0.065, 0.0, 0.09]) + j[:3] * 0.3
            target = self.ee + np.array([0.03, 0.0, -0.20]) + j[3:] * 0.3
            up = [1, 0, 0]
        elif view == "side":
            eye = np.array([0.58, -0.75, TABLE_Z + 0.45]) + j[:3]
            target = np.array([0.56, 0.0, TABLE_Z + 0.08]) + j[3:]
            up = [0, 0, 1]
        else:
            eye = np.array([1.25, 0.0, TABLE_Z + 0.55]) + j[:3]
            target = np.array([0.52, 0.0, TABLE_Z + 0.06]) + j[3:]
            up = [0, 0, 1]
        return eye.tolist(), target.tolist(), up

    def render(self, view: str) -> np.ndarray:
        p = self.p
        eye, target, up = self.camera_pose(view)
        view_matrix = p.computeViewMatrix(eye, target, up)
        _, _, rgba, _, _ = p.getCameraImage(
            self.size, self.size, view_matrix, self.projections[view], renderer=p.ER_TINY_RENDERER, physicsClientId=self.cid
        )
        return np.asarray(rgba, np.uint8).reshape(self.size, self.size, 4)[..., :3].copy()


def expert_action(ee: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The scripted expert: straight toward the grasp point, at most MAX_STEP_M a step."""
    delta = goal - ee
    n = np.linalg.norm(delta)
    return delta if n <= MAX_STEP_M else delta * (MAX_STEP_M / n)


def classify(ee: np.ndarray, goal: np.ndarray, radius: float, stopped_out: bool) -> str:
    """success (inside the graspable region), near_miss (within twice its radius), wrong_turn,
    or out_of_workspace (the controller was stopped for leaving the allowed box)."""
    if stopped_out:
        return "out_of_workspace"
    distance = float(np.linalg.norm(np.asarray(ee) - np.asarray(goal)))
    if distance <= radius:
        return "success"
    if distance <= 2 * radius:
        return "near_miss"
    return "wrong_turn"
