"""Unification of source actions into 10 Hz, 7-D end-effector deltas (pure numpy/scipy).

Every source kind is first turned into a continuous end-effector path (positions and orientations at
known times); the path is resampled on a 0.1 s grid (linear in position, slerp in orientation) and
differenced back into deltas. Working on the path, not on the deltas, conserves an episode's total
displacement and net rotation exactly, whatever the source rate.

Conventions: deltas are expressed in the robot base frame, rotations compose on the left
(R[k+1] = dR[k] @ R[k]); euler angles are extrinsic roll-pitch-yaw about x, y, z (scipy "xyz");
quaternions are (x, y, z, w); the gripper is absolute, 1 = open, 0 = closed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from schemas.errors import EpisodeError
from schemas.lake import TARGET_HZ

_EPS = 1e-9


@dataclass(frozen=True)
class EEPath:
    """End-effector path: positions [K, 3] and orientations (K rotations) at increasing times [K]."""

    times: np.ndarray
    positions: np.ndarray
    rotations: Rotation


@dataclass(frozen=True)
class UnifiedActions:
    """The unified episode: actions [J, 7] float32 at times [J], and for each unified step the index of
    the source step whose frame is nearest in time."""

    times: np.ndarray
    actions: np.ndarray
    frame_index: np.ndarray


def rotations_from_repr(values: np.ndarray, repr_: str) -> Rotation:
    """Rotations from an array [T, k] in the named representation."""
    values = np.asarray(values, dtype=np.float64)
    n = values.shape[0]
    if repr_ == "none":
        return Rotation.identity(n)
    if repr_ == "euler":
        return Rotation.from_euler("xyz", values)
    if repr_ == "axis_angle":
        return Rotation.from_rotvec(values)
    if repr_ == "quat":
        norms = np.linalg.norm(values, axis=1)
        if np.any(norms < 1e-6):
            raise EpisodeError("rotation quaternion with zero norm")
        return Rotation.from_quat(values / norms[:, None])
    raise EpisodeError(f"unknown rotation repr {repr_!r}")


def _accumulate(rot_deltas: Rotation) -> Rotation:
    """Orientations R[0] = I, R[k+1] = dR[k] @ R[k]: T deltas give T + 1 orientations."""
    quats = np.empty((len(rot_deltas) + 1, 4))
    current = Rotation.identity()
    quats[0] = current.as_quat()
    for k, d in enumerate(rot_deltas):
        current = d * current
        quats[k + 1] = current.as_quat()
    return Rotation.from_quat(quats)


def path_from_deltas(translation: np.ndarray, rot_deltas: Rotation, hz: float) -> EEPath:
    """Step k's delta moves the effector from time k/hz to (k+1)/hz: T deltas give T + 1 path points."""
    t = np.asarray(translation, dtype=np.float64)
    positions = np.vstack([np.zeros((1, 3)), np.cumsum(t, axis=0)])
    times = np.arange(len(t) + 1, dtype=np.float64) / hz
    return EEPath(times, positions, _accumulate(rot_deltas))


def path_from_velocities(velocity: np.ndarray, angular: np.ndarray, repr_: str, hz: float) -> EEPath:
    """Each source step's velocity is held over its duration 1/hz (m/s, rad/s). Euler and axis-angle
    rates integrate to a rotation of rate/hz; a quaternion is taken as the rotation over one step."""
    dt = 1.0 / hz
    v = np.asarray(velocity, dtype=np.float64) * dt
    if repr_ == "quat":
        rot = rotations_from_repr(angular, "quat")
    else:
        rot = rotations_from_repr(np.asarray(angular, dtype=np.float64) * dt, repr_)
    return path_from_deltas(v, rot, hz)


def path_from_poses(positions: np.ndarray, orientations: Rotation, hz: float) -> EEPath:
    """Absolute poses: pose k is where the effector is at time k/hz (T poses, T - 1 intervals)."""
    p = np.asarray(positions, dtype=np.float64)
    if len(p) < 2:
        raise EpisodeError("absolute-pose episode needs at least 2 steps to form a motion")
    times = np.arange(len(p), dtype=np.float64) / hz
    return EEPath(times, p - p[0], orientations)


def resample_grid(duration: float, target_hz: float = TARGET_HZ) -> np.ndarray:
    """Grid 0, 0.1, ... with its last point clamped to the path's end, so the end is reached exactly."""
    step = 1.0 / target_hz
    n = max(1, math.ceil(duration / step - 1e-6))
    grid = np.arange(n + 1, dtype=np.float64) * step
    grid[-1] = duration
    return grid


def resample_path(path: EEPath, target_hz: float = TARGET_HZ) -> EEPath:
    """Positions linearly interpolated, orientations slerped, on the target-rate grid."""
    duration = float(path.times[-1] - path.times[0])
    if duration <= 0:
        raise EpisodeError("episode has no duration to resample")
    grid = resample_grid(duration, target_hz) + path.times[0]
    positions = np.column_stack([np.interp(grid, path.times, path.positions[:, i]) for i in range(3)])
    rotations = Slerp(path.times, path.rotations)(np.clip(grid, path.times[0], path.times[-1]))
    return EEPath(grid, positions, rotations)


def path_to_deltas(path: EEPath) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive differences: translation deltas [J, 3] and euler rotation deltas [J, 3]."""
    dpos = np.diff(path.positions, axis=0)
    rel = path.rotations[1:] * path.rotations[:-1].inv()
    return dpos, rel.as_euler("xyz")


def gripper_to_absolute(raw: np.ndarray, convention: str, fill: float = 1.0) -> np.ndarray:
    """Source gripper values -> absolute opening, 1 = open, 0 = closed."""
    g = np.asarray(raw, dtype=np.float64).reshape(-1)
    if convention == "open_is_1":
        return np.clip(g, 0.0, 1.0)
    if convention == "close_is_1":
        return 1.0 - np.clip(g, 0.0, 1.0)
    if convention == "relative_close_positive":
        # RT-1 style: +1 close, -1 open, 0 hold. The start state is the opposite of the first command
        # (Octo's rel2abs); with no command at all the gripper stays open.
        cmd = np.where(g > 0.5, 1, np.where(g < -0.5, -1, 0))
        nonzero = np.flatnonzero(cmd)
        state = 1.0 if (len(nonzero) == 0 or cmd[nonzero[0]] > 0) else 0.0
        out = np.empty_like(g)
        for k, c in enumerate(cmd):
            if c > 0:
                state = 0.0
            elif c < 0:
                state = 1.0
            out[k] = state
        return out
    if convention == "none":
        return np.full_like(g, float(fill))
    raise EpisodeError(f"unknown gripper convention {convention!r}")


def unify_path(path: EEPath, gripper: np.ndarray, hz: float, n_frames: int, target_hz: float = TARGET_HZ) -> UnifiedActions:
    """Resample a path and attach gripper values and nearest source frames to each unified step.

    The gripper of unified step j is held from the last source step at or before its time; its frame
    is the source frame nearest in time (source frame k is at k/hz)."""
    grid_path = resample_path(path, target_hz)
    dpos, drot = path_to_deltas(grid_path)
    times = grid_path.times[:-1]
    src = np.clip(np.floor(times * hz + _EPS).astype(np.int64), 0, len(gripper) - 1)
    frame = np.clip(np.floor(times * hz + 0.5).astype(np.int64), 0, n_frames - 1)
    actions = np.column_stack([dpos, drot, np.asarray(gripper, dtype=np.float64)[src]]).astype(np.float32)
    return UnifiedActions(times, actions, frame)


def unify_actions(
    kind: str,
    translation: np.ndarray,
    rotation: np.ndarray,
    rotation_repr: str,
    gripper: np.ndarray,
    hz: float,
    target_hz: float = TARGET_HZ,
) -> UnifiedActions:
    """Source actions of any supported kind (T steps) -> unified 10 Hz actions."""
    translation = np.asarray(translation, dtype=np.float64)
    n = len(translation)
    if n == 0:
        raise EpisodeError("empty episode (no steps)")
    if kind == "eef_delta":
        path = path_from_deltas(translation, rotations_from_repr(rotation, rotation_repr), hz)
    elif kind == "eef_velocity":
        path = path_from_velocities(translation, rotation, rotation_repr, hz)
    elif kind == "eef_abs":
        path = path_from_poses(translation, rotations_from_repr(rotation, rotation_repr), hz)
    else:
        raise EpisodeError(f"action kind {kind!r} cannot be unified")
    return unify_path(path, gripper, hz, n_frames=n, target_hz=target_hz)
