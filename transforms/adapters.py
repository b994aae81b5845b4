"""Adapters: a DatasetSpec applied to a decoded RLDS episode gives the lake's rows for it."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from schemas.errors import EpisodeError
from schemas.spec import ROTATION_WIDTH, DatasetSpec
from transforms.images import lake_jpeg
from transforms.rlds import DecodedEpisode, as_text
from transforms.unify import gripper_to_absolute, unify_actions


@dataclass(frozen=True)
class RecordRef:
    """Where an episode came from: its identity in the source."""

    dataset: str
    source: str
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
        raise EpisodeError(f"action size mismatch: {what} needs {width} values from index {start} of {path!r}, which holds {size}")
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
                raise EpisodeError(f"action size mismatch: gripper key {g.key!r} holds {g_arr.shape[1]} values; the spec needs an index")
            raw_grip = g_arr
        else:
            raw_grip = _slice(g_arr if g_arr.ndim == 2 else g_arr[:, None], g.key, g.index, 1, "gripper")[:, 0]
    for name, arr in (("translation", translation), ("rotation", rotation), ("gripper", raw_grip)):
        if not np.all(np.isfinite(arr)):
            bad = int(np.flatnonzero(~np.isfinite(arr).reshape(len(arr), -1).all(axis=1))[0])
            raise EpisodeError(f"non-finite {name} action at step {bad}")
    return translation, rotation, gripper_to_absolute(raw_grip, g.convention, g.fill)


def episode_identity(episode: DecodedEpisode, ref: RecordRef) -> str:
    """The source's own id when it has one (bridge's episode_id, episode_metadata), else the record's
    content hash: stable across re-reads, so re-ingesting or re-appending an episode is idempotent."""
    for key in ("episode_id", "episode_metadata/episode_id", "episode_metadata/file_path"):
        if key in episode.top:
            text = as_text(episode.top[key])
            if text:
                if key == "episode_metadata/file_path":
                    # file paths repeat across episodes in some datasets: add the record hash
                    return f"{text}#{ref.sha1[:12]}"
                return text
    return ref.sha1[:20]


def unify_episode(episode: DecodedEpisode, spec: DatasetSpec, ref: RecordRef) -> EpisodeRows:
    """All lake rows of one episode; raises EpisodeError (-> quarantine) when it cannot be unified."""
    if episode.n_steps == 0:
        raise EpisodeError("empty episode (no steps)")
    translation, rotation, gripper = extract_actions(episode, spec)
    unified = unify_actions(
        spec.action.kind, translation, rotation, spec.action.rotation.repr, gripper, spec.hz
    )
    if spec.language and spec.language not in episode.steps:
        raise EpisodeError(f"missing key {spec.language!r} in steps (language)")
    language = as_text(episode.steps[spec.language][0]) if spec.language else ""
    is_terminal_src = episode.steps.get("is_terminal")
    last_terminal = bool(is_terminal_src[-1]) if is_terminal_src else False

    episode_id = episode_identity(episode, ref)
    n = len(unified.times)
    frames: dict[str, list] = {k: [] for k in ("dataset", "episode_id", "step_id", "camera", "jpeg", "height", "width")}
    for role, obs_key in spec.cameras.items():
        images = episode.steps.get(f"observation/{obs_key}")
        if images is None:
            raise EpisodeError(f"missing image key 'observation/{obs_key}' (camera {role})")
        bgr = role in spec.bgr_cameras
        converted: dict[int, tuple[bytes, int, int]] = {}
        for j, k in enumerate(unified.frame_index.tolist()):
            if k not in converted:
                try:
                    converted[k] = lake_jpeg(images[k], bgr=bgr)
                except EpisodeError as exc:
                    raise EpisodeError(f"{exc} (camera {role}, source step {k})") from None
            jpeg, h, w = converted[k]
            frames["dataset"].append(spec.name)
            frames["episode_id"].append(episode_id)
            frames["step_id"].append(j)
            frames["camera"].append(role)
            frames["jpeg"].append(jpeg)
            frames["height"].append(h)
            frames["width"].append(w)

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
    }
    episodes = {
        "dataset": [spec.name],
        "episode_id": [episode_id],
        "n_steps": [n],
        "source_n_steps": [episode.n_steps],
        "source_hz": [spec.hz],
        "language_instruction": [language],
        "source": [ref.source],
        "source_shard": [ref.shard],
        "record_index": [ref.index],
        "record_sha1": [ref.sha1],
    }
    return EpisodeRows(episode_id, {"episodes": episodes, "steps": steps, "frames": frames})


def record_ref(dataset: str, source: str, shard: str, index: int, raw: bytes) -> RecordRef:
    return RecordRef(dataset, source, shard, index, hashlib.sha1(raw).hexdigest())
