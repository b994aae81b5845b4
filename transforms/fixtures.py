"""Synthetic Open-X fixtures: tfds RLDS builder dirs named and shaped like the real datasets (feature
keys, nesting, dtypes, JPEG/PNG encoding, control rate, from the shared Open-X facts copied into
tests/data/oxe_datasets.json and the real features.json of bridge and language_table), with smooth
end-effector motion and images rendered from it. Each raw action is derived from a known
ground-truth motion, so tests can check that the adapters recover it.

Real exports have quirks, each a fixture option of its own (`QUIRKS`):
- `int_ids`: `episode_metadata/episode_id` an int32 unique only within one `file_path` (0 included),
  as BridgeData V2's tfds export numbers the trajectories of each raw file;
- `val_repeats_train`: a `val` split holding the very records of `train`;
- `dummy_frames`: in every third episode one camera is missing: RLDS stores a constant (black) frame
  for it, flagged `has_image_k = False` where the layout has those flags.
`bridge_dataset` (BridgeData V2 as rail-berkeley exports it, not a registry row: a spec file is
written beside it) has integer ids per file path by nature."""

from __future__ import annotations

import contextlib
import io
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

FIXTURE_VERSION = "0.1.0"
DEFAULT_IMAGE_SIZE = 64
TASKS = (
    "pick up the {o}",
    "push the {o} to the left",
    "put the {o} in the bowl",
    "open the drawer near the {o}",
    "reach the {o}",
    "move the {o} forward",
)
OBJECTS = ("red mug", "blue block", "bottle", "sponge", "carrot", "cloth")


@dataclass(frozen=True)
class Motion:
    """Ground truth at source steps k = 0..T (k/hz s): positions [T+1, 3] (m), rotations, and the
    gripper state commanded at each step [T+1] (1 = open)."""

    hz: float
    positions: np.ndarray
    rotations: Rotation
    gripper: np.ndarray
    joints: np.ndarray

    @property
    def n_steps(self) -> int:
        return len(self.positions) - 1


def episode_rng(seed: int, dataset: str, index: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(dataset.encode()), index])


def synth_motion(rng: np.random.Generator, hz: float, rotate: bool = True, gripper: str = "close_midway") -> Motion:
    """A reach: minimum-jerk path between two workspace points with a lateral wiggle, smooth yaw and a
    little roll/pitch, and a gripper that closes part-way (or stays put)."""
    duration = rng.uniform(2.0, 4.0)
    n = max(3, int(round(duration * hz)))
    tau = np.linspace(0.0, 1.0, n + 1)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    start = rng.uniform([0.3, -0.2, 0.05], [0.6, 0.2, 0.3])
    goal = rng.uniform([0.3, -0.2, 0.05], [0.6, 0.2, 0.3])
    wiggle = rng.uniform(-0.03, 0.03, 3)[None, :] * np.sin(np.pi * tau)[:, None]
    positions = start + (goal - start) * s[:, None] + wiggle
    if rotate:
        yaw = rng.uniform(-0.6, 0.6) * s
        roll = rng.uniform(-0.15, 0.15) * np.sin(np.pi * tau)
        pitch = rng.uniform(-0.15, 0.15) * s
        rotations = Rotation.from_euler("xyz", np.column_stack([roll, pitch, yaw]))
    else:
        rotations = Rotation.identity(n + 1)
    if gripper == "close_midway":
        g = np.ones(n + 1)
        g[int(rng.uniform(0.45, 0.75) * n) :] = 0.0
    else:
        g = np.full(n + 1, 0.0 if gripper == "closed" else 1.0)
    joints = np.cumsum(rng.normal(0, 0.01, (n + 1, 7)), axis=0)
    return Motion(hz, positions, rotations, g, joints)


# --- raw action parts, each a function of the motion at steps 0..T-1 ------------------------------


def _dpos(m: Motion) -> np.ndarray:
    return np.diff(m.positions, axis=0)


def _drot(m: Motion) -> Rotation:
    return m.rotations[1:] * m.rotations[:-1].inv()


def _rel_gripper(m: Motion) -> np.ndarray:
    g = m.gripper[:-1]
    prev = np.concatenate([[1.0], g[:-1]])
    return np.where((prev == 1) & (g == 0), 1.0, np.where((prev == 0) & (g == 1), -1.0, 0.0))


def _terminate3(m: Motion) -> np.ndarray:
    out = np.tile([0, 1, 0], (m.n_steps, 1))
    out[-1] = [1, 0, 0]
    return out


def _last(m: Motion) -> np.ndarray:
    out = np.zeros(m.n_steps)
    out[-1] = 1
    return out


PARTS: dict[str, Callable[[Motion], np.ndarray]] = {
    "dpos": _dpos,
    "drot_euler": lambda m: _drot(m).as_euler("xyz"),
    "drot_quat": lambda m: _drot(m).as_quat(),
    "vel": lambda m: _dpos(m) * m.hz,
    "angvel_euler": lambda m: _drot(m).as_euler("xyz") * m.hz,
    "pos": lambda m: m.positions[:-1],
    "rot_euler": lambda m: m.rotations[:-1].as_euler("xyz"),
    "g_open01": lambda m: m.gripper[:-1, None],
    "g_open_pm1": lambda m: 2 * m.gripper[:-1, None] - 1,
    "g_close01": lambda m: 1 - m.gripper[:-1, None],
    "g_close_pm1": lambda m: 1 - 2 * m.gripper[:-1, None],
    "g_rel": lambda m: _rel_gripper(m)[:, None],
    "joint_vel": lambda m: np.diff(m.joints, axis=0) * m.hz,
    "joints": lambda m: m.joints[:-1],
    "terminate": lambda m: _last(m)[:, None],
    "terminate3": _terminate3,
    "zeros2": lambda m: np.zeros((m.n_steps, 2)),
    "zeros1": lambda m: np.zeros((m.n_steps, 1)),
    "xy": lambda m: _dpos(m)[:, :2],
}


@dataclass(frozen=True)
class Field:
    """One action (or observation) tensor: concatenated parts, cast to dtype; scalar when shape ()."""

    parts: tuple[str, ...]
    dtype: str = "float32"
    scalar: bool = False

    def values(self, m: Motion) -> np.ndarray:
        arr = np.concatenate([np.asarray(PARTS[p](m), dtype=np.float64).reshape(m.n_steps, -1) for p in self.parts], axis=1)
        if self.scalar:
            arr = arr[:, 0]
        if self.dtype == "bool":
            return arr > 0.5
        return arr.astype(self.dtype)

    def width(self, m: Motion) -> int:
        return self.values(m).shape[1] if not self.scalar else 0


@dataclass(frozen=True)
class Layout:
    """How one real dataset lays out its features (only what the fixtures need)."""

    name: str
    hz: float
    images: dict[str, tuple[int, int]]
    action: "Field | dict[str, Field]"
    language: str = "observation"  # observation | step | codes
    image_format: str = "jpeg"
    bgr: tuple[str, ...] = ()
    state_dim: int = 0
    state_key: str = "state"
    rotate: bool = True
    gripper: str = "close_midway"
    episode_id: bool = False
    episode_metadata: bool = False
    metadata_ids: bool = False  # episode_metadata/episode_id: int32, unique only within a file_path
    camera_flags: bool = False  # episode_metadata/has_image_k per image key (and has_language)
    language_embedding: bool = True
    extra_obs: dict[str, int] = field(default_factory=dict)


F = Field
RT1_EXTRA = {
    "base_displacement_vector": F(("zeros2",)),
    "base_displacement_vertical_rotation": F(("zeros1",)),
    "terminate_episode": F(("terminate3",), "int32"),
}

LAYOUTS: dict[str, Layout] = {
    layout.name: layout
    for layout in [
        Layout(
            "fractal20220817_data",
            3,
            {"image": (256, 320)},
            {
                "world_vector": F(("dpos",)),
                "rotation_delta": F(("drot_euler",)),
                "gripper_closedness_action": F(("g_rel",)),
                **RT1_EXTRA,
            },
        ),
        Layout(
            "bridge",
            5,
            {"image": (480, 640)},
            {
                "terminate_episode": F(("terminate",), scalar=True),
                "world_vector": F(("dpos",)),
                "open_gripper": F(("g_open01",), "bool", scalar=True),
                "rotation_delta": F(("drot_euler",)),
            },
            image_format="png",
            state_dim=7,
            episode_id=True,
        ),
        Layout(
            "taco_play",
            15,
            {"rgb_static": (150, 200), "rgb_gripper": (84, 84)},
            {
                "actions": F(("pos", "rot_euler", "g_open_pm1")),
                "rel_actions_world": F(("dpos", "drot_euler", "g_open_pm1")),
                "rel_actions_gripper": F(("dpos", "drot_euler", "g_open_pm1")),
                "terminate_episode": F(("terminate",), scalar=True),
            },
            state_dim=15,
            state_key="robot_obs",
        ),
        Layout(
            "jaco_play",
            10,
            {"image": (224, 224), "image_wrist": (224, 224)},
            {
                "world_vector": F(("dpos",)),
                "gripper_closedness_action": F(("g_rel",)),
                "terminate_episode": F(("terminate3",), "int32"),
            },
            rotate=False,
            state_dim=7,
            state_key="end_effector_cartesian_pos",
        ),
        Layout(
            "berkeley_cable_routing",
            10,
            {"image": (128, 128), "top_image": (128, 128), "wrist45_image": (128, 128), "wrist225_image": (128, 128)},
            {
                "world_vector": F(("vel",)),
                "rotation_delta": F(("angvel_euler",)),
                "terminate_episode": F(("terminate",), scalar=True),
            },
            gripper="closed",
            state_dim=7,
            state_key="robot_state",
        ),
        Layout(
            "stanford_hydra_dataset_converted_externally_to_rlds",
            10,
            {"image": (240, 320), "wrist_image": (240, 320)},
            F(("dpos", "drot_euler", "g_close01")),
            language="step",
            bgr=("image", "wrist_image"),
            state_dim=27,
            episode_metadata=True,
        ),
        Layout(
            "austin_buds_dataset_converted_externally_to_rlds",
            20,
            {"image": (128, 128), "wrist_image": (128, 128)},
            F(("dpos", "drot_euler", "g_close_pm1")),
            language="step",
            state_dim=24,
            episode_metadata=True,
        ),
        Layout(
            "nyu_franka_play_dataset_converted_externally_to_rlds",
            3,
            {"image": (128, 128), "image_additional_view": (128, 128)},
            F(("joint_vel", "dpos", "drot_euler", "g_open01", "terminate")),
            language="step",
            state_dim=13,
            episode_metadata=True,
        ),
        Layout(
            "ucsd_kitchen_dataset_converted_externally_to_rlds",
            2,
            {"image": (480, 640)},
            F(("pos", "rot_euler", "g_open01", "terminate")),
            language="step",
            state_dim=21,
            episode_metadata=True,
        ),
        Layout(
            "furniture_bench_dataset_converted_externally_to_rlds",
            10,
            {"image": (224, 224), "wrist_image": (224, 224)},
            F(("vel", "drot_quat", "g_close_pm1")),
            language="step",
            state_dim=35,
            episode_metadata=True,
        ),
        Layout(
            "language_table",
            10,
            {"rgb": (360, 640)},
            F(("xy",)),
            language="codes",
            rotate=False,
            gripper="open",
            episode_id=True,
            language_embedding=False,
            extra_obs={"effector_translation": 2, "effector_target_translation": 2},
        ),
        Layout(
            "bridge_dataset",
            5,
            {"image_0": (256, 256), "image_1": (256, 256), "image_2": (256, 256), "image_3": (256, 256)},
            F(("dpos", "drot_euler", "g_open01")),
            language="step_text",
            state_dim=7,
            episode_metadata=True,
            metadata_ids=True,
            camera_flags=True,
        ),
        Layout(
            "toto",
            30,
            {"image": (480, 640)},
            {
                "world_vector": F(("dpos",)),
                "rotation_delta": F(("drot_euler",)),
                "open_gripper": F(("g_open01",), "bool", scalar=True),
                "terminate_episode": F(("terminate",), scalar=True),
            },
            state_dim=7,
        ),
    ]
}

# what `rtcache fixtures` writes by default: the registry's datasets (bridge_dataset is a lab format)
DEFAULT_DATASETS = tuple(n for n in LAYOUTS if n != "bridge_dataset")
QUIRKS = ("int_ids", "val_repeats_train", "dummy_frames")
FILE_PATH_EPISODES = 4  # with integer ids: episodes per source file path

# Spec files written beside fixtures whose dataset is not a registry row (the format a lab uses).
FIXTURE_SPECS = {
    "bridge_dataset": {
        "name": "bridge_dataset",
        "hz": 5,
        "cameras": {"front": "image_0", "side": "image_1", "side2": "image_2", "wrist": "image_3"},
        "camera_present": {
            "front": "episode_metadata/has_image_0",
            "side": "episode_metadata/has_image_1",
            "side2": "episode_metadata/has_image_2",
            "wrist": "episode_metadata/has_image_3",
        },
        "language": "language_instruction",
        "state": {"key": "observation/state", "start": 0},
        "action": {
            "kind": "eef_delta",
            "translation": {"key": "action", "start": 0},
            "rotation": {"key": "action", "start": 3, "repr": "euler"},
            "gripper": {"key": "action", "index": 6, "convention": "open_is_1"},
        },
        "notes": "BridgeData V2 (rail-berkeley bridge_dataset 1.0.0): 7-D end-effector deltas, gripper 1 = open; "
        "episode_id is unique only within a file_path; has_image_k flags placeholder cameras.",
        "source": "rail-berkeley/bridge_data_v2 tfds export (feature names and types)",
    },
}


def scaled_size(hw: tuple[int, int], image_size: Optional[int]) -> tuple[int, int]:
    """Real size when image_size is None, else the longest side scaled to image_size."""
    if image_size is None:
        return hw
    h, w = hw
    s = image_size / max(h, w)
    return max(8, int(round(h * s))), max(8, int(round(w * s)))


def render_frame(
    position: np.ndarray, rotation: Rotation, gripper: float, view: int, hw: tuple[int, int], hue: float
) -> np.ndarray:
    """A cheap image that changes with the motion: a textured table that shifts with the effector
    for wrist views, and a disc at the effector's projection (size ~ height, colour ~ gripper)."""
    h, w = hw
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    yy /= h
    xx /= w
    x, y, z = position
    yaw = rotation.as_euler("xyz")[2]
    if view % 2 == 1:  # wrist-like: the world moves in the image
        u0, v0 = 0.5, 0.5
        xx = xx + (y * 2.0)
        yy = yy + (x - 0.45) * 2.0
    else:
        u0 = 0.5 + y * 2.0 * (1 if view % 4 == 0 else -1)
        v0 = 0.85 - z * 2.0
    checker = ((np.floor(xx * 8 + np.cos(yaw) * 0.5) + np.floor(yy * 8)) % 2).astype(np.float32)
    base = np.stack([0.35 + 0.3 * np.cos(2 * np.pi * (hue + c / 3)) for c in range(3)]).astype(np.float32)
    img = base[None, None, :] * (0.75 + 0.25 * checker[..., None]) * (0.7 + 0.3 * yy[..., None])
    r = 0.05 + 0.25 * z
    dx = (np.mgrid[0:h, 0:w][1] / w) - u0
    dy = (np.mgrid[0:h, 0:w][0] / h) - v0
    disc = (dx**2 + dy**2) < r**2
    color = np.array([0.1, 0.85, 0.2] if gripper > 0.5 else [0.9, 0.15, 0.1], np.float32)
    img[disc] = color
    bar = disc & (np.abs(dx * np.sin(yaw) - dy * np.cos(yaw)) < r * 0.15)
    img[bar] = 1.0
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def fixture_features(layout: Layout, hw: dict[str, tuple[int, int]], sample: Motion, int_ids: bool = False):
    import tensorflow_datasets as tfds

    tf_ = tfds.features
    obs: dict = {}
    for key in layout.images:
        enc = "jpeg" if layout.image_format == "jpeg" else None
        obs[key] = tf_.Image(shape=(*hw[key], 3), dtype=np.uint8, encoding_format=enc)
    if layout.state_dim:
        obs[layout.state_key] = tf_.Tensor(shape=(layout.state_dim,), dtype=np.float32)
    for k, d in layout.extra_obs.items():
        obs[k] = tf_.Tensor(shape=(d,), dtype=np.float32)
    step: dict = {}
    if layout.language == "observation":
        obs["natural_language_instruction"] = tf_.Tensor(shape=(), dtype=np.str_)
        if layout.language_embedding:
            obs["natural_language_embedding"] = tf_.Tensor(shape=(512,), dtype=np.float32)
    elif layout.language == "codes":
        obs["instruction"] = tf_.Tensor(shape=(512,), dtype=np.int32)
    else:
        step["language_instruction"] = tf_.Text() if layout.language == "step_text" else tf_.Tensor(shape=(), dtype=np.str_)
        step["language_embedding"] = tf_.Tensor(shape=(512,), dtype=np.float32)
        step["discount"] = tf_.Scalar(dtype=np.float32)

    def tensor(f: Field):
        dtype = {"float32": np.float32, "int32": np.int32, "bool": np.bool_}[f.dtype]
        shape = () if f.scalar else (f.values(sample).shape[1],)
        return tf_.Tensor(shape=shape, dtype=dtype)

    if isinstance(layout.action, dict):
        action = tf_.FeaturesDict({k: tensor(f) for k, f in layout.action.items()})
    else:
        action = tensor(layout.action)
    step.update(
        {
            "action": action,
            "observation": tf_.FeaturesDict(obs),
            "is_first": tf_.Tensor(shape=(), dtype=np.bool_),
            "is_last": tf_.Tensor(shape=(), dtype=np.bool_),
            "is_terminal": tf_.Tensor(shape=(), dtype=np.bool_),
            "reward": tf_.Scalar(dtype=np.float32),
        }
    )
    top: dict = {"steps": tf_.Dataset(step)}
    if layout.episode_id:
        top["episode_id"] = tf_.Tensor(shape=(), dtype=np.str_)
    if layout.episode_metadata:
        meta: dict = {"file_path": tf_.Tensor(shape=(), dtype=np.str_)}
        if layout.metadata_ids or int_ids:
            meta["episode_id"] = tf_.Scalar(dtype=np.int32)
        if layout.camera_flags:
            meta.update({f"has_image_{k}": tf_.Scalar(dtype=np.bool_) for k in range(len(layout.images))})
            meta["has_language"] = tf_.Scalar(dtype=np.bool_)
        top["episode_metadata"] = tf_.FeaturesDict(meta)
    return tf_.FeaturesDict(top)


def motion_for(layout: Layout, seed: int, index: int) -> Motion:
    """The ground-truth motion of episode `index` of a fixture dataset."""
    return synth_motion(episode_rng(seed, layout.name, index), layout.hz, layout.rotate, layout.gripper)


def dummy_camera(layout: Layout, index: int, quirks: frozenset) -> Optional[str]:
    """The image key stored as a placeholder in this episode (the `dummy_frames` quirk), if any."""
    if "dummy_frames" in quirks and index % 3 == 1 and len(layout.images) > 1:
        return list(layout.images)[-1]
    return None


def _metadata(layout: Layout, seed: int, index: int, dummy: Optional[str], int_ids: bool) -> dict:
    if not int_ids:
        return {"file_path": f"/data/{layout.name}/episode_{seed}_{index:05d}.npy"}
    meta: dict = {
        "file_path": f"/data/{layout.name}/raw/seed{seed}/traj_group{index // FILE_PATH_EPISODES}.npy",
        "episode_id": np.int32(index % FILE_PATH_EPISODES),
    }
    if layout.camera_flags:
        meta.update({f"has_image_{k}": key != dummy for k, key in enumerate(layout.images)})
        meta["has_language"] = True
    return meta


def _episode(layout: Layout, seed: int, index: int, hw: dict[str, tuple[int, int]], quirks: frozenset = frozenset()) -> dict:
    m = motion_for(layout, seed, index)
    rng = episode_rng(seed + 1, layout.name, index)
    instruction = rng.choice(TASKS).format(o=rng.choice(OBJECTS))
    embedding = rng.normal(size=512).astype(np.float32)
    hue = (zlib.crc32(layout.name.encode()) % 1000) / 1000.0
    if isinstance(layout.action, dict):
        actions = {k: f.values(m) for k, f in layout.action.items()}
    else:
        actions = layout.action.values(m)
    n_steps = m.n_steps
    dummy = dummy_camera(layout, index, quirks)
    steps = []
    for k in range(n_steps):
        obs: dict = {}
        for view, key in enumerate(layout.images):
            if key == dummy:
                obs[key] = np.zeros((*hw[key], 3), np.uint8)  # RLDS's placeholder for a missing camera
                continue
            img = render_frame(m.positions[k], m.rotations[k], m.gripper[k], view, hw[key], hue)
            obs[key] = img[..., ::-1].copy() if key in layout.bgr else img
        if layout.state_dim:
            state = np.zeros(layout.state_dim, np.float32)
            state[:3] = m.positions[k]
            if layout.state_dim >= 6:
                state[3:6] = m.rotations[k].as_euler("xyz")
            if layout.state_dim > 6:
                state[6] = m.gripper[k]
            obs[layout.state_key] = state
        for key, d in layout.extra_obs.items():
            obs[key] = m.positions[k, :d].astype(np.float32)
        step: dict = {}
        if layout.language == "observation":
            obs["natural_language_instruction"] = instruction
            if layout.language_embedding:
                obs["natural_language_embedding"] = embedding
        elif layout.language == "codes":
            codes = np.zeros(512, np.int32)
            b = instruction.encode()
            codes[: len(b)] = np.frombuffer(b, np.uint8)
            obs["instruction"] = codes
        else:
            step["language_instruction"] = instruction
            step["language_embedding"] = embedding
            step["discount"] = np.float32(1.0)
        step.update(
            {
                "action": {n: v[k] for n, v in actions.items()} if isinstance(actions, dict) else actions[k],
                "observation": obs,
                "is_first": k == 0,
                "is_last": k == n_steps - 1,
                "is_terminal": k == n_steps - 1,
                "reward": np.float32(1.0 if k == n_steps - 1 else 0.0),
            }
        )
        steps.append(step)
    ep: dict = {"steps": steps}
    if layout.episode_id:
        ep["episode_id"] = f"{layout.name}-{seed}-{index:05d}"
    if layout.episode_metadata:
        ep["episode_metadata"] = _metadata(layout, seed, index, dummy, layout.metadata_ids or "int_ids" in quirks)
    return ep


def _check_quirks(layout: Layout, quirks: frozenset) -> None:
    from schemas.errors import RTCacheError

    unknown = sorted(set(quirks) - set(QUIRKS))
    if unknown:
        raise RTCacheError(f"unknown fixture quirk {unknown[0]!r} (known: {', '.join(QUIRKS)})")
    if "int_ids" in quirks and not layout.episode_metadata:
        raise RTCacheError(f"quirk int_ids needs a dataset with episode_metadata ({layout.name} has none)")


def write_fixture(
    out: str | Path,
    name: str,
    episodes: int = 4,
    seed: int = 0,
    image_size: Optional[int] = DEFAULT_IMAGE_SIZE,
    start_index: int = 0,
    quirks: Sequence[str] = (),
) -> Path:
    """Write one fixture dataset as a tfds builder dir out/<name>/<version>; returns that dir. A
    dataset that is not a registry row gets its spec file beside it, out/<name>.spec.json."""
    import tensorflow_datasets as tfds
    from absl import logging as absl_logging

    tfds.disable_progress_bar()
    absl_logging.set_verbosity(absl_logging.ERROR)
    layout = LAYOUTS[name]
    quirks = frozenset(quirks)
    _check_quirks(layout, quirks)
    hw = {k: scaled_size(v, image_size) for k, v in layout.images.items()}
    sample = motion_for(layout, seed, start_index)
    features = fixture_features(layout, hw, sample, "int_ids" in quirks)
    examples = [(i, _episode(layout, seed, i, hw, quirks)) for i in range(start_index, start_index + episodes)]
    splits = {"train": examples, **({"val": examples} if "val_repeats_train" in quirks else {})}
    with contextlib.redirect_stdout(io.StringIO()):  # tfds prints "Downloading and preparing ..."
        tfds.dataset_builders.store_as_tfds_dataset(
            name=name,
            version=FIXTURE_VERSION,
            features=features,
            split_datasets=splits,
            data_dir=str(out),
            disable_shuffling=True,
            description=f"RT-Cache synthetic fixture shaped like Open-X {name} (seed {seed}).",
        )
    if name in FIXTURE_SPECS:
        import json

        spec_path(out, name).write_text(json.dumps(FIXTURE_SPECS[name], indent=1) + "\n")
    return Path(out) / name / FIXTURE_VERSION


def spec_path(out: str | Path, name: str) -> Path:
    """Where write_fixture puts the spec file of a dataset that is not a registry row."""
    return Path(out) / f"{name}.spec.json"


def write_fixtures(
    out: str | Path,
    datasets: Sequence[str] = DEFAULT_DATASETS,
    episodes: int = 4,
    seed: int = 0,
    image_size: Optional[int] = DEFAULT_IMAGE_SIZE,
    quirks: Sequence[str] = (),
) -> list[Path]:
    unknown = [d for d in datasets if d not in LAYOUTS]
    if unknown:
        from schemas.errors import RTCacheError

        raise RTCacheError(f"unknown fixture dataset {unknown[0]!r} (known: {', '.join(LAYOUTS)})")
    for d in datasets:
        _check_quirks(LAYOUTS[d], frozenset(quirks))
    paths = [write_fixture(out, d, episodes, seed, image_size, quirks=quirks) for d in datasets]
    scratch = Path(out) / "downloads"  # tfds leaves an empty download dir beside the builders
    if scratch.is_dir() and not any(scratch.iterdir()):
        scratch.rmdir()
    return paths
