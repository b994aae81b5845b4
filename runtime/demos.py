"""Scripted expert demonstrations recorded as a tfds RLDS dataset with its spec, so they enter the
memory through `rtcache append` exactly as a lab's new episodes would."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from runtime.sim import HZ, MAX_ACTIONS, OBJECTS, VIEWS, Conditions, PandaScene, expert_action

DEMO_DATASET = "sim_panda_reach"
DEMO_VERSION = "1.0.0"
HOLD_STEPS = 3  # zero actions at the goal, so a retrieval there replays "stay"

# The spec of the demo dataset (the registry format): 10 Hz end-effector deltas, no rotation.
DEMO_SPEC = {
    "name": DEMO_DATASET,
    "hz": HZ,
    "cameras": {v: f"{v}_image" for v in VIEWS},
    "language": "language_instruction",
    "action": {"kind": "eef_delta", "translation": {"key": "action", "start": 0}, "rotation": {"repr": "none"},
               "gripper": {"convention": "none", "fill": 1.0}},
    "notes": "RT-Cache PyBullet Panda reaching demonstrations (scripted expert).",
    "source": "runtime/demos.py",
}


def expert_episode(scene: PandaScene, cond: Conditions) -> dict:
    """Run the expert from the start pose to the object's grasp point, rendering every view."""
    ee = scene.reset(cond)
    goal = scene.goal()
    frames = {v: [] for v in VIEWS}
    actions, positions = [], [ee.copy()]
    for _ in range(MAX_ACTIONS):
        for v in VIEWS:
            frames[v].append(scene.render(v))
        a = expert_action(ee, goal)
        if np.linalg.norm(goal - ee) < 1e-3:
            break
        actions.append(a)
        ee, _ = scene.step(a)
        positions.append(ee.copy())
    for _ in range(HOLD_STEPS):  # at the goal: the last frames map to zero motion
        actions.append(np.zeros(3))
        for v in VIEWS:
            frames[v].append(scene.render(v))
        positions.append(ee.copy())
    frames = {v: f[: len(actions)] for v, f in frames.items()}
    return {"frames": frames, "actions": np.asarray(actions), "positions": np.asarray(positions), "goal": goal}


def _features(size: int):
    import tensorflow_datasets as tfds

    tfds.disable_progress_bar()

    f = tfds.features
    return f.FeaturesDict({
        "steps": f.Dataset({
            "observation": f.FeaturesDict({
                **{f"{v}_image": f.Image(shape=(size, size, 3), dtype=np.uint8, encoding_format="jpeg") for v in VIEWS},
                "ee_position": f.Tensor(shape=(3,), dtype=np.float32),
            }),
            "action": f.Tensor(shape=(7,), dtype=np.float32),
            "language_instruction": f.Text(),
            "reward": f.Scalar(dtype=np.float32),
            "is_first": f.Tensor(shape=(), dtype=np.bool_),
            "is_last": f.Tensor(shape=(), dtype=np.bool_),
            "is_terminal": f.Tensor(shape=(), dtype=np.bool_),
        }),
        "episode_metadata": f.FeaturesDict({"file_path": f.Tensor(shape=(), dtype=np.str_)}),
    })


def to_rlds_episode(ep: dict, name: str, obj: str) -> dict:
    n = len(ep["actions"])
    steps = []
    for k in range(n):
        a = np.zeros(7, np.float32)
        a[:3] = ep["actions"][k]
        a[6] = 1.0
        steps.append({
            "observation": {**{f"{v}_image": ep["frames"][v][k] for v in VIEWS},
                            "ee_position": ep["positions"][k].astype(np.float32)},
            "action": a, "language_instruction": f"reach the {obj}", "reward": float(k == n - 1),
            "is_first": k == 0, "is_last": k == n - 1, "is_terminal": k == n - 1,
        })
    return {"steps": steps, "episode_metadata": {"file_path": name}}


def write_demos(out: str | Path, conditions: Sequence[Conditions], image_size: int = 128, tag: str = "reach",
                dataset: str = DEMO_DATASET) -> tuple[Path, Path]:
    """Record the expert under each condition; write the RLDS builder dir and its spec file.
    Returns (builder dir, spec path)."""
    import tensorflow_datasets as tfds

    scene = PandaScene(image_size)
    try:
        examples = []
        for i, c in enumerate(conditions):
            ep = expert_episode(scene, c)
            name = f"sim://{tag}/{c.obj}/{i:03d}/{c.xy[0]:.4f},{c.xy[1]:.4f},{c.yaw:.4f}"
            examples.append((i, to_rlds_episode(ep, name, c.obj)))
    finally:
        scene.close()
    out = Path(out)
    import shutil

    shutil.rmtree(out / dataset / DEMO_VERSION, ignore_errors=True)  # tfds refuses to overwrite
    with contextlib.redirect_stdout(io.StringIO()):
        tfds.dataset_builders.store_as_tfds_dataset(
            name=dataset, version=DEMO_VERSION, features=_features(image_size), split_datasets={"train": examples},
            data_dir=str(out), disable_shuffling=True, description="RT-Cache PyBullet Panda expert demonstrations.")
    scratch = out / "downloads"
    if scratch.is_dir() and not any(scratch.iterdir()):
        scratch.rmdir()
    spec = out / f"{dataset}.spec.json"
    spec.write_text(json.dumps({**DEMO_SPEC, "name": dataset}, indent=1))
    return out / dataset / DEMO_VERSION, spec


def few_shot_conditions(objects: Sequence[str] = OBJECTS) -> list[Conditions]:
    """The few-shot demos: each object at each of the 9 grid placements."""
    return [c for o in objects for c in Conditions.demo_grid(o)]
