"""The dataset spec: how one tfds RLDS dataset maps onto the unified action space.

A registry row and a user's spec file are the same thing (a `DatasetSpec`), validated by the same
JSON Schema (`dataset_spec.schema.json` beside this file)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal, Optional

from schemas.errors import RTCacheError

SPEC_SCHEMA_PATH = Path(__file__).with_name("dataset_spec.schema.json")

ActionKind = Literal["eef_delta", "eef_velocity", "eef_abs", "joint"]
RotationRepr = Literal["euler", "quat", "axis_angle", "none"]
GripperConvention = Literal["open_is_1", "close_is_1", "relative_close_positive", "none"]

ROTATION_WIDTH = {"euler": 3, "quat": 4, "axis_angle": 3, "none": 0}
# The source's own identifiers of an episode, composed in this order when a spec names none.
DEFAULT_EPISODE_KEYS = ("episode_id", "episode_metadata/file_path", "episode_metadata/episode_id")
MAX_ERROR_CHARS = 300  # a refusal is one line of bounded length, whatever the input held


@dataclass(frozen=True)
class TranslationSpec:
    key: str
    start: int = 0


@dataclass(frozen=True)
class RotationSpec:
    repr: RotationRepr
    key: Optional[str] = None
    start: int = 0


@dataclass(frozen=True)
class GripperSpec:
    convention: GripperConvention
    key: Optional[str] = None
    index: Optional[int] = None
    fill: float = 1.0


@dataclass(frozen=True)
class StateSpec:
    """The step's end-effector position: 3 values of `key` from `start`."""

    key: str
    start: int = 0


@dataclass(frozen=True)
class ActionSpec:
    kind: ActionKind
    translation: Optional[TranslationSpec] = None
    rotation: Optional[RotationSpec] = None
    gripper: Optional[GripperSpec] = None


@dataclass(frozen=True)
class DatasetSpec:
    name: str
    hz: float
    cameras: dict[str, str]
    action: ActionSpec
    language: Optional[str] = None
    bgr_cameras: tuple[str, ...] = ()
    camera_present: dict[str, str] = field(default_factory=dict)
    episode_keys: tuple[str, ...] = DEFAULT_EPISODE_KEYS
    state: Optional[StateSpec] = None
    exclude: Optional[str] = None
    notes: str = ""
    source: str = ""
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def filter_reason(self) -> Optional[str]:
        """Why this dataset cannot be unified, or None when it can."""
        if self.exclude:
            return self.exclude
        if self.action.kind == "joint":
            return "joint-space actions: no end-effector action to unify"
        return None

    def to_dict(self) -> dict[str, Any]:
        """The spec as its JSON form (what a spec file holds)."""
        out: dict[str, Any] = {"name": self.name, "hz": self.hz, "cameras": dict(self.cameras)}
        if self.language:
            out["language"] = self.language
        if self.bgr_cameras:
            out["bgr_cameras"] = list(self.bgr_cameras)
        if self.camera_present:
            out["camera_present"] = dict(self.camera_present)
        if self.episode_keys != DEFAULT_EPISODE_KEYS:
            out["episode_keys"] = list(self.episode_keys)
        if self.state:
            out["state"] = asdict(self.state)
        if self.exclude:
            out["exclude"] = self.exclude
        action: dict[str, Any] = {"kind": self.action.kind}
        for part in ("translation", "rotation", "gripper"):
            value = getattr(self.action, part)
            if value is not None:
                action[part] = {k: v for k, v in asdict(value).items() if v is not None}
        out["action"] = action
        return out

    def config_hash(self) -> str:
        """Hash of everything that changes how the data is unified (not notes or sources)."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()


@lru_cache(maxsize=1)
def _validator():
    import jsonschema

    schema = json.loads(SPEC_SCHEMA_PATH.read_text())
    return jsonschema.Draft202012Validator(schema)


def spec_from_dict(data: dict[str, Any], origin: str = "spec") -> DatasetSpec:
    """Validate a spec's JSON form and build the typed spec; errors name the origin and the field."""
    errors = sorted(_validator().iter_errors(data), key=lambda e: list(e.path))
    if errors:
        err = errors[0]
        where = "/".join(str(p) for p in err.path) or "(top level)"
        raise RTCacheError(f"{origin}: invalid dataset spec at {where}: {_bounded(err.message)}")
    from schemas.names import check_name

    check_name("dataset", data["name"])
    for role in data["cameras"]:
        check_name("camera role", role)
    a = data["action"]
    tr = a.get("translation")
    rot = a.get("rotation")
    gr = a.get("gripper")
    action = ActionSpec(
        kind=a["kind"],
        translation=TranslationSpec(**tr) if tr else None,
        rotation=RotationSpec(**rot) if rot else None,
        gripper=GripperSpec(**gr) if gr else None,
    )
    if action.rotation and action.rotation.repr != "none" and not action.rotation.key:
        raise RTCacheError(f"{origin}: invalid dataset spec at action/rotation: a key is required unless repr is none")
    if action.gripper and action.gripper.convention != "none" and not action.gripper.key:
        raise RTCacheError(f"{origin}: invalid dataset spec at action/gripper: a key is required unless convention is none")
    bgr = tuple(data.get("bgr_cameras", ()))
    for field_name, roles in (("bgr_cameras", bgr), ("camera_present", data.get("camera_present", {}))):
        unknown = [r for r in roles if r not in data["cameras"]]
        if unknown:
            raise RTCacheError(
                f"{origin}: invalid dataset spec at {field_name}: unknown camera role {_bounded(repr(unknown[0]))}"
            )
    return DatasetSpec(
        name=data["name"],
        hz=float(data["hz"]),
        cameras=dict(data["cameras"]),
        action=action,
        language=data.get("language"),
        bgr_cameras=bgr,
        camera_present=dict(data.get("camera_present", {})),
        episode_keys=tuple(data.get("episode_keys", DEFAULT_EPISODE_KEYS)),
        state=StateSpec(**data["state"]) if data.get("state") else None,
        exclude=data.get("exclude"),
        notes=data.get("notes", ""),
        source=data.get("source", ""),
    )


def _bounded(text: str) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= MAX_ERROR_CHARS else text[: MAX_ERROR_CHARS - 1] + "…"


MAX_SPEC_BYTES = 1 << 20


def _load_yaml(text: str) -> Any:
    """YAML without anchors and aliases: a spec never needs them, and an alias bomb (a few hundred
    bytes expanding to gigabytes) must be refused before it expands."""
    import yaml

    class NoAliasLoader(yaml.SafeLoader):
        def compose_node(self, parent, index):
            if self.check_event(yaml.AliasEvent):
                raise yaml.YAMLError("anchors and aliases are not allowed in a spec")
            event = self.peek_event()
            if getattr(event, "anchor", None):
                raise yaml.YAMLError("anchors and aliases are not allowed in a spec")
            return super().compose_node(parent, index)

    return yaml.load(text, Loader=NoAliasLoader)


def load_spec_file(path: str | Path) -> DatasetSpec:
    """Read a spec file (JSON, or YAML with the same keys)."""
    spec_path = Path(path)
    if not spec_path.is_file():
        raise RTCacheError(f"{spec_path}: spec file not found")
    if spec_path.stat().st_size > MAX_SPEC_BYTES:
        raise RTCacheError(f"{spec_path}: a spec file is at most {MAX_SPEC_BYTES} bytes")
    try:
        text = spec_path.read_text()
        if spec_path.suffix.lower() in (".yaml", ".yml"):
            data = _load_yaml(text)
        else:
            data = json.loads(text)
    except Exception as exc:  # parse errors of either format
        raise RTCacheError(f"{spec_path}: cannot parse spec: {_bounded(exc)}") from None
    if not isinstance(data, dict):
        raise RTCacheError(f"{spec_path}: a spec must be a JSON/YAML object")
    return spec_from_dict(data, origin=str(spec_path))
