"""Adapters: a DatasetSpec applied to a decoded RLDS episode gives the lake's rows for it (its id is
decided beforehand for the whole dataset: transforms/identity.py)."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

from schemas.errors import EpisodeError
from schemas.lake import STATE_DIM, TARGET_HZ
from schemas.spec import ROTATION_WIDTH, DatasetSpec
from transforms.images import lake_jpeg
from transforms.rlds import DecodedEpisode, as_text
from transforms.unify import gripper_to_absolute, unify_actions

# The longest episode the lake takes: 10,000 unified steps (1,000 s at 10 Hz; Open-X episodes last
# seconds to minutes). A wrong rate in a spec must not turn 62 steps into millions.
MAX_UNIFIED_STEPS = 10_000


@dataclass(frozen=True)
class RecordRef:
    """Where an episode came from: its identity in the source."""

    dataset: str
    source: str
    split: str
    shard: str
    index: int
    sha1: str

    @property
    def reference(self) -> str:
        return f"{self.shard}#{self.index}"


@dataclass
class EpisodeRows:
    """Columnar rows of one unified episode, one dict of columns per lake table."""

    episode_id: str
    tables: dict[str, dict[str, list]] = field(default_factory=dict)


def _column(episode: DecodedEpisode, path: str) -> np.ndarray:
    if path not in episode.steps:
        raise EpisodeError(f"missing key {path!r} in steps")
    try:
        return np.asarray(np.stack([np.asarray(v) for v in episode.steps[path]]), dtype=np.float64)
    except (ValueError, TypeError) as exc:
        raise EpisodeError(f"key {path!r} is not numeric: {exc}") from None


def _slice(arr: np.ndarray, path: str, start: int, width: int, what: str) -> np.ndarray:
    if arr.ndim != 2 or arr.shape[1] < start + width:
        size = arr.shape[1] if arr.ndim == 2 else 1
        raise EpisodeError(
            f"action size mismatch: {what} needs {width} values from index {start} of {path!r}, which holds {size}"
        )
    return arr[:, start : start + width]


def extract_actions(episode: DecodedEpisode, spec: DatasetSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(translation [T,3], rotation [T,k], gripper [T] absolute) as the spec says; checks finiteness."""
    a = spec.action
    assert a.translation and a.rotation and a.gripper
    t_arr = _column(episode, a.translation.key)
    translation = _slice(t_arr, a.translation.key, a.translation.start, 3, "translation")
    width = ROTATION_WIDTH[a.rotation.repr]
    if width:
        r_arr = t_arr if a.rotation.key == a.translation.key else _column(episode, a.rotation.key)
        rotation = _slice(r_arr, a.rotation.key, a.rotation.start, width, f"rotation ({a.rotation.repr})")
    else:
        rotation = np.zeros((len(translation), 0))
    g = a.gripper
    if g.convention == "none":
        raw_grip = np.zeros(len(translation))
    else:
        g_arr = _column(episode, g.key)
        if g.index is None:
            if g_arr.ndim == 2 and g_arr.shape[1] == 1:
                g_arr = g_arr[:, 0]
            if g_arr.ndim != 1:
                raise EpisodeError(
                    f"action size mismatch: gripper key {g.key!r} holds {g_arr.shape[1]} values; the spec needs an index"
                )
            raw_grip = g_arr
        else:
            raw_grip = _slice(g_arr if g_arr.ndim == 2 else g_arr[:, None], g.key, g.index, 1, "gripper")[:, 0]
    for name, arr in (("translation", translation), ("rotation", rotation), ("gripper", raw_grip)):
        if not np.all(np.isfinite(arr)):
            bad = int(np.flatnonzero(~np.isfinite(arr).reshape(len(arr), -1).all(axis=1))[0])
            raise EpisodeError(f"non-finite {name} action at step {bad}")
    return translation, rotation, gripper_to_absolute(raw_grip, g.convention, g.fill)


def _episode_flags(episode: DecodedEpisode, path: str, n_source: int, what: str) -> np.ndarray:
    """A boolean per source step from an episode-level value (e.g. episode_metadata/has_image_1) or
    a per-step one."""
    if path in episode.top:
        return np.full(n_source, bool(np.asarray(episode.top[path]).reshape(-1)[0]))
    if path in episode.steps:
        return np.asarray([bool(np.asarray(v).reshape(-1)[0]) for v in episode.steps[path]])
    raise EpisodeError(f"missing key {path!r} ({what})")


def _camera_frames(episode: DecodedEpisode, spec: DatasetSpec, role: str, obs_key: str, frame_index: np.ndarray) -> list:
    """(LakeFrame, dummy) of each unified step for one camera role; each source frame converted once."""
    images = episode.steps.get(f"observation/{obs_key}")
    if images is None:
        raise EpisodeError(f"missing image key 'observation/{obs_key}' (camera {role})")
    present_path = spec.camera_present.get(role)
    present = _episode_flags(episode, present_path, episode.n_steps, f"camera_present of {role}") if present_path else None
    bgr = role in spec.bgr_cameras
    converted: dict[int, tuple] = {}
    out = []
    for k in frame_index.tolist():
        if k not in converted:
            try:
                frame = lake_jpeg(images[k], bgr=bgr)
            except EpisodeError as exc:
                raise EpisodeError(f"{exc} (camera {role}, source step {k})") from None
            converted[k] = (frame, frame.constant or (present is not None and not present[k]))
        out.append(converted[k])
    return out


def _states(episode: DecodedEpisode, spec: DatasetSpec, frame_index: np.ndarray) -> list:
    """The end-effector position of the source step each unified step stores the frame of."""
    if spec.state is None:
        return [None] * len(frame_index)
    values = _slice(_column(episode, spec.state.key), spec.state.key, spec.state.start, STATE_DIM, "state")
    if not np.all(np.isfinite(values)):
        bad = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
        raise EpisodeError(f"non-finite state at step {bad}")
    return [values[k].astype(np.float32).tolist() for k in frame_index.tolist()]


FRAME_COLUMNS = ("dataset", "episode_id", "step_id", "camera", "jpeg", "height", "width", "dummy", "source_step")


def first_steps(frame_index: np.ndarray) -> np.ndarray:
    """For each unified step, the first unified step that shows the same source frame (the frame
    index never decreases along an episode: a repeated frame is a run of equal indices)."""
    frame_index = np.asarray(frame_index, np.int64)
    if len(frame_index) == 0:
        return np.zeros(0, np.int64)
    starts = np.r_[True, frame_index[1:] != frame_index[:-1]]
    return np.flatnonzero(starts)[np.cumsum(starts) - 1]


def check_unified_length(n_source: int, hz: float) -> None:
    """Refuse, before resampling, an episode whose unified length passes the per-episode limit."""
    n = int(math.ceil(n_source / hz * TARGET_HZ))
    if n > MAX_UNIFIED_STEPS:
        raise EpisodeError(
            f"episode of {n_source} steps at {hz:g} Hz gives {n} unified steps, over the limit of {MAX_UNIFIED_STEPS}"
        )


def unify_episode(episode: DecodedEpisode, spec: DatasetSpec, ref: RecordRef, episode_id: str) -> EpisodeRows:
    """All lake rows of one episode; raises EpisodeError (-> quarantine) when it cannot be unified."""
    if episode.n_steps == 0:
        raise EpisodeError("empty episode (no steps)")
    check_unified_length(episode.n_steps, spec.hz)
    translation, rotation, gripper = extract_actions(episode, spec)
    unified = unify_actions(spec.action.kind, translation, rotation, spec.action.rotation.repr, gripper, spec.hz)
    if spec.language and spec.language not in episode.steps:
        raise EpisodeError(f"missing key {spec.language!r} in steps (language)")
    language = as_text(episode.steps[spec.language][0]) if spec.language else ""
    is_terminal_src = episode.steps.get("is_terminal")
    last_terminal = bool(is_terminal_src[-1]) if is_terminal_src else False

    n = len(unified.times)
    shown = first_steps(unified.frame_index)
    keep = np.flatnonzero(shown == np.arange(n))
    frames: dict[str, list] = {k: [] for k in FRAME_COLUMNS}
    for role, obs_key in spec.cameras.items():
        converted = _camera_frames(episode, spec, role, obs_key, unified.frame_index[keep])
        for j, (frame, dummy) in zip(keep.tolist(), converted):
            for name, value in (
                ("dataset", spec.name),
                ("episode_id", episode_id),
                ("step_id", j),
                ("camera", role),
                ("jpeg", frame.jpeg),
                ("height", frame.height),
                ("width", frame.width),
                ("dummy", dummy),
                ("source_step", int(unified.frame_index[j])),
            ):
                frames[name].append(value)

    step_ids = list(range(n))
    steps = {
        "dataset": [spec.name] * n,
        "episode_id": [episode_id] * n,
        "step_id": step_ids,
        "t": unified.times.tolist(),
        "action": [row for row in unified.actions],
        "is_first": [j == 0 for j in step_ids],
        "is_last": [j == n - 1 for j in step_ids],
        "is_terminal": [j == n - 1 and last_terminal for j in step_ids],
        "language_instruction": [language] * n,
        "state": _states(episode, spec, unified.frame_index),
        "frame_step": shown.tolist(),
    }
    episodes = {
        "dataset": [spec.name],
        "episode_id": [episode_id],
        "n_steps": [n],
        "source_n_steps": [episode.n_steps],
        "source_hz": [spec.hz],
        "language_instruction": [language],
        "source": [ref.source],
        "split": [ref.split],
        "source_shard": [ref.shard],
        "record_index": [ref.index],
        "record_sha1": [ref.sha1],
    }
    return EpisodeRows(episode_id, {"episodes": episodes, "steps": steps, "frames": frames})


def record_ref(dataset: str, source: str, split: str, shard: str, index: int, raw: bytes) -> RecordRef:
    return RecordRef(dataset, source, split, shard, index, hashlib.sha1(raw).hexdigest())
