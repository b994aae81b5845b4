"""A builder's `features.json` read as plain JSON (no TensorFlow): every feature path of an episode and
of its steps with kind, dtype and shape; a spec checked against them before anything runs; and a
spec drafted from them (`rtcache spec init`).

Paths are the spec's: from the step's root with `/` separators (`action`, `action/world_vector`,
`observation/image`), episode-level ones from the episode's root (`episode_metadata/file_path`)."""

from __future__ import annotations

import difflib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

from schemas.errors import SourceError
from schemas.spec import DatasetSpec

NUMERIC = {"float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64", "bool"}


@dataclass(frozen=True)
class Feature:
    path: str
    kind: str  # tensor | image | text | other (a feature connector we do not read)
    dtype: str
    shape: tuple[Optional[int], ...]

    @property
    def size(self) -> Optional[int]:
        """Values in one element (None when a dimension is unknown)."""
        n = 1
        for d in self.shape:
            if d is None:
                return None
            n *= d
        return n

    def describe(self) -> str:
        dims = "x".join("?" if d is None else str(d) for d in self.shape) or "scalar"
        return f"{self.kind} {self.dtype} {dims}"


@dataclass(frozen=True)
class Features:
    """A builder's features: `steps` (paths within a step) and `episode` (top-level paths)."""

    path: str  # the features.json file
    steps: dict[str, Feature]
    episode: dict[str, Feature]


def _shape(doc: dict) -> tuple[Optional[int], ...]:
    dims = (doc.get("shape") or {}).get("dimensions", [])
    return tuple(None if int(d) < 0 else int(d) for d in dims)


def _flatten(doc: dict, prefix: str, out: dict[str, Feature], sequences: dict[str, dict]) -> None:
    for name, feat in (doc.get("featuresDict") or {}).get("features", {}).items():
        path = f"{prefix}{name}"
        if "featuresDict" in feat:
            _flatten(feat, path + "/", out, sequences)
        elif "sequence" in feat:
            sequences[path] = feat["sequence"].get("feature", {})
        elif "tensor" in feat:
            out[path] = Feature(path, "tensor", str(feat["tensor"].get("dtype", "?")), _shape(feat["tensor"]))
        elif "image" in feat:
            out[path] = Feature(path, "image", str(feat["image"].get("dtype", "uint8")), _shape(feat["image"]))
        elif "text" in feat:
            out[path] = Feature(path, "text", "string", ())
        else:
            out[path] = Feature(path, "other", "?", ())


def read_features(builder_dir: str | Path) -> Features:
    """The builder's features.json as flat paths; a malformed file is one error naming it."""
    path = Path(builder_dir) / "features.json"
    try:
        doc = json.loads(path.read_text())
        episode: dict[str, Feature] = {}
        sequences: dict[str, dict] = {}
        _flatten(doc, "", episode, sequences)
        steps: dict[str, Feature] = {}
        if "steps" in sequences:
            _flatten(sequences["steps"], "", steps, {})
    except (OSError, ValueError, AttributeError, TypeError) as exc:
        raise SourceError(str(path), f"unreadable features.json: {type(exc).__name__}: {str(exc)[:120]}") from None
    if not steps:
        raise SourceError(str(path), "features.json declares no `steps` sequence: not an RLDS dataset")
    return Features(str(path), steps, episode)


def _closest(key: str, candidates) -> str:
    match = difflib.get_close_matches(key, sorted(candidates), n=1, cutoff=0.5)
    return f" (did you mean {match[0]}?)" if match else ""


class _Checker:
    def __init__(self, features: Features, origin: str):
        self.features, self.origin = features, origin

    def fail(self, what: str, key: str, problem: str) -> None:
        raise SourceError(self.features.path, f"the {self.origin} spec's {what} {key!r}: {problem}")

    def step(self, what: str, key: str) -> Feature:
        feat = self.features.steps.get(key)
        if feat is None:
            self.fail(what, key, "no such step feature" + _closest(key, self.features.steps))
        return feat

    def numeric(self, what: str, key: str, need: int, scalar_ok: bool = False) -> None:
        feat = self.step(what, key)
        if feat.kind != "tensor" or feat.dtype not in NUMERIC:
            self.fail(what, key, f"is {feat.describe()}, not a numeric tensor")
        if feat.shape == () and not scalar_ok:
            self.fail(what, key, f"is a scalar; {need} values are needed")
        if feat.size is not None and feat.shape != () and feat.size < need:
            self.fail(what, key, f"holds {feat.size} values ({feat.describe()}); the spec reads up to value {need}")


def check_spec(spec: DatasetSpec, features: Features, origin: Optional[str] = None) -> None:
    """Every key path the spec names exists in the builder's features with a usable kind and size;
    else a SourceError naming the key, the closest real one and the features file. A filtered spec
    (joint-space, excluded) names no keys that are read."""
    if spec.filter_reason:
        return
    c = _Checker(features, origin or repr(spec.name))
    for role, key in spec.cameras.items():
        feat = c.step(f"camera {role}", f"observation/{key}")
        image_like = feat.kind == "image" or (feat.kind == "tensor" and feat.dtype == "uint8" and len(feat.shape) == 3)
        encoded = feat.kind == "tensor" and feat.dtype == "string"  # JPEG/PNG bytes stored as a string tensor
        if not (image_like or encoded):
            c.fail(f"camera {role}", f"observation/{key}", f"is {feat.describe()}, not an image")
    action = spec.action
    if action.translation:
        c.numeric("action.translation key", action.translation.key, action.translation.start + 3)
    if action.rotation and action.rotation.key and action.rotation.repr != "none":
        width = 4 if action.rotation.repr == "quat" else 3
        c.numeric("action.rotation key", action.rotation.key, action.rotation.start + width)
    if action.gripper and action.gripper.key and action.gripper.convention != "none":
        index = action.gripper.index
        c.numeric("action.gripper key", action.gripper.key, (index or 0) + 1, scalar_ok=index is None)
    if spec.state:
        c.numeric("state key", spec.state.key, spec.state.start + 3)
    if spec.language:
        feat = c.step("language", spec.language)
        if not (feat.kind == "text" or feat.dtype in ("string", "int32", "uint8")):
            c.fail("language", spec.language, f"is {feat.describe()}, not text (a string or UTF-8 codes)")
    for role, key in spec.camera_present.items():
        feat = features.steps.get(key) or features.episode.get(key)
        if feat is None:
            c.fail(f"camera_present of {role}", key, "no such feature" + _closest(key, {**features.steps, **features.episode}))
        if feat.dtype != "bool":
            c.fail(f"camera_present of {role}", key, f"is {feat.describe()}, not a boolean")


def draft_spec(name: str, features: Features, hz: Optional[float] = None) -> tuple[dict[str, Any], list[str]]:
    """A spec drafted from the features: image features become cameras, the first numeric action
    tensor of 7 or more values an eef_delta action laid out as RT-X does ([xyz, rpy, gripper]), a
    text or string instruction the language key. Returns (spec, the guesses for the user to confirm);
    `hz` is not in features.json and must be given."""
    cameras, confirm = {}, []
    for path, feat in sorted(features.steps.items()):
        if path.startswith("observation/") and (feat.kind == "image" or (feat.dtype == "uint8" and len(feat.shape) == 3)):
            key = path[len("observation/") :]
            role = "wrist" if "wrist" in key or "hand" in key else ("front" if not cameras else key.replace("/", "_"))
            cameras[role] = key
            confirm.append(f"camera {role} <- observation/{key} ({feat.describe()}): is the role right?")
    numeric = {p: f for p, f in features.steps.items() if f.kind == "tensor" and f.dtype in NUMERIC}
    action: dict[str, Any] = {"kind": "eef_delta"}
    flat = numeric.get("action")
    if flat is not None and (flat.size or 0) >= 7:
        action.update(
            translation={"key": "action", "start": 0},
            rotation={"key": "action", "start": 3, "repr": "euler"},
            gripper={"key": "action", "index": 6, "convention": "open_is_1"},
        )
        confirm.append(
            f"action <- action ({flat.describe()}) read as [dx dy dz, droll dpitch dyaw, gripper]: kind, order and gripper convention?"
        )
    else:
        parts = {p: f for p, f in numeric.items() if p.startswith("action/")}
        vec3 = [p for p, f in sorted(parts.items()) if f.size == 3]
        trans = next((p for p in vec3 if any(w in p for w in ("world", "pos", "trans", "xyz"))), vec3[0] if vec3 else None)
        rot = next((p for p in vec3 if p != trans and any(w in p for w in ("rot", "orient", "euler"))), None)
        grip = next((p for p, f in sorted(parts.items()) if "grip" in p and f.size in (None, 1)), None)
        if trans:
            action["translation"] = {"key": trans, "start": 0}
        action["rotation"] = {"key": rot, "start": 0, "repr": "euler"} if rot else {"repr": "none"}
        action["gripper"] = {"key": grip, "convention": "open_is_1"} if grip else {"convention": "none"}
        confirm.append(
            f"action <- translation {trans}, rotation {rot}, gripper {grip}: kind (eef_delta/eef_velocity/eef_abs/joint), "
            "rotation repr and gripper convention?"
        )
    spec: dict[str, Any] = {"name": name, "hz": hz if hz is not None else 10, "cameras": cameras, "action": action}
    text = [p for p, f in sorted(features.steps.items()) if f.kind == "text" or (f.dtype == "string" and f.shape == ())]
    lang = next((p for p in text if "instruction" in p or "language" in p), None)
    if lang:
        spec["language"] = lang
        confirm.append(f"language <- {lang}")
    if hz is None:
        confirm.insert(0, "hz: the control rate is not in features.json: 10 is a placeholder")
    return spec, confirm
