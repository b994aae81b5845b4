"""Scripted expert demonstrations recorded as a tfds RLDS dataset with its spec, so they enter the
memory through `rtcache append` exactly as a lab's new episodes would."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from sim.push import PUSH_DATASET, PushConditions, expert_push_actions, in_fresh_push_scene
from sim.scene import HZ, MAX_ACTIONS, VIEWS, Conditions, PandaScene, expert_action

DEMO_DATASET = "sim_panda_reach"
DEMO_VERSION = "1.0.0"
HOLD_STEPS = 3  # zero actions at the goal, so a retrieval there replays "stay"

# The spec of the demo dataset (the registry format): 10 Hz end-effector deltas, no rotation.
DEMO_SPEC = {
    "name": DEMO_DATASET,
    "hz": HZ,
    "cameras": {v: f"{v}_image" for v in VIEWS},
    "language": "language_instruction",
    "action": {
        "kind": "eef_delta",
        "translation": {"key": "action", "start": 0},
        "rotation": {"repr": "none"},
        "gripper": {"convention": "none", "fill": 1.0},
    },
    "state": {"key": "observation/ee_position", "start": 0},  # the end-effector position, for the image+state key
    "notes": "RT-Cache PyBullet Panda reaching demonstrations (scripted expert).",
    "source": "sim/demos.py",
}


def expert_episode(scene: PandaScene, cond: Conditions) -> dict:
    """Run the expert from the start pose to the object's grasp point, rendering every view."""
    ee = scene.reset(cond)
    goal = scene.goal()
    frames = {view: [] for view in VIEWS}
    actions, positions = [], [ee.copy()]
    for _ in range(MAX_ACTIONS):
        for view in VIEWS:
            frames[view].append(scene.render(view))
        action = expert_action(ee, goal)
        if np.linalg.norm(goal - ee) < 1e-3:
            break
        actions.append(action)
        ee, _ = scene.step(action)
        positions.append(ee.copy())
    for _ in range(HOLD_STEPS):  # at the goal: the last frames map to zero motion
        actions.append(np.zeros(3))
        for view in VIEWS:
            frames[view].append(scene.render(view))
        positions.append(ee.copy())
    frames = {view: f[: len(actions)] for view, f in frames.items()}
    return {"frames": frames, "actions": np.asarray(actions), "positions": np.asarray(positions), "goal": goal}


def demo_features(size: int):
    import tensorflow_datasets as tfds

    tfds.disable_progress_bar()

    feature_types = tfds.features
    return feature_types.FeaturesDict(
        {
            "steps": feature_types.Dataset(
                {
                    "observation": feature_types.FeaturesDict(
                        {
                            **{
                                f"{v}_image": feature_types.Image(shape=(size, size, 3), dtype=np.uint8, encoding_format="jpeg")
                                for v in VIEWS
                            },
                            "ee_position": feature_types.Tensor(shape=(3,), dtype=np.float32),
                        }
                    ),
                    "action": feature_types.Tensor(shape=(7,), dtype=np.float32),
                    "language_instruction": feature_types.Text(),
                    "reward": feature_types.Scalar(dtype=np.float32),
                    "is_first": feature_types.Tensor(shape=(), dtype=np.bool_),
                    "is_last": feature_types.Tensor(shape=(), dtype=np.bool_),
                    "is_terminal": feature_types.Tensor(shape=(), dtype=np.bool_),
                }
            ),
            "episode_metadata": feature_types.FeaturesDict({"file_path": feature_types.Tensor(shape=(), dtype=np.str_)}),
        }
    )


def to_rlds_episode(episode: dict, name: str, obj: str) -> dict:
    n = len(episode["actions"])
    steps = []
    for k in range(n):
        action = np.zeros(7, np.float32)
        action[:3] = episode["actions"][k]
        action[6] = 1.0
        steps.append(
            {
                "observation": {
                    **{f"{v}_image": episode["frames"][v][k] for v in VIEWS},
                    "ee_position": episode["positions"][k].astype(np.float32),
                },
                "action": action,
                "language_instruction": f"reach the {obj}",
                "reward": float(k == n - 1),
                "is_first": k == 0,
                "is_last": k == n - 1,
                "is_terminal": k == n - 1,
            }
        )
    return {"steps": steps, "episode_metadata": {"file_path": name}}


def write_demos(
    out: str | Path, conditions: Sequence[Conditions], image_size: int = 128, tag: str = "reach", dataset: str = DEMO_DATASET
) -> tuple[Path, Path]:
    """Record the expert under each condition; write the RLDS builder dir and its spec file.
    Returns (builder dir, spec path)."""
    import tensorflow_datasets as tfds

    scene = PandaScene(image_size)
    try:
        examples = []
        for i, cond in enumerate(conditions):
            episode = expert_episode(scene, cond)
            name = f"sim://{tag}/{cond.obj}/{i:03d}/{cond.xy[0]:.4f},{cond.xy[1]:.4f},{cond.yaw:.4f}"
            examples.append((i, to_rlds_episode(episode, name, cond.obj)))
    finally:
        scene.close()
    out = Path(out)
    import shutil

    shutil.rmtree(out / dataset / DEMO_VERSION, ignore_errors=True)  # tfds refuses to overwrite
    with contextlib.redirect_stdout(io.StringIO()):
        tfds.dataset_builders.store_as_tfds_dataset(
            name=dataset,
            version=DEMO_VERSION,
            features=demo_features(image_size),
            split_datasets={"train": examples},
            data_dir=str(out),
            disable_shuffling=True,
            description="RT-Cache PyBullet Panda expert demonstrations.",
        )
    scratch = out / "downloads"
    if scratch.is_dir() and not any(scratch.iterdir()):
        scratch.rmdir()
    spec = out / f"{dataset}.spec.json"
    spec.write_text(json.dumps({**DEMO_SPEC, "name": dataset}, indent=1))
    return out / dataset / DEMO_VERSION, spec


def write_push_demo(out, image_size: int = 128):
    """The single expert push episode as a tfds RLDS dataset (+ spec), for `rtcache append`."""
    import shutil

    import tensorflow_datasets as tfds

    tfds.disable_progress_bar()
    actions, frames, path = in_fresh_push_scene(image_size, lambda step: expert_push_actions(step, PushConditions()))
    episode = {
        "actions": np.asarray(actions),
        "frames": {v: [f[v] for f in frames] for v in VIEWS},
        "positions": np.asarray(path),
    }
    example = to_rlds_episode(episode, "sim://push/block/000", "block")
    for step in example["steps"]:
        step["language_instruction"] = "push the block to the green target"
    out = Path(out)
    shutil.rmtree(out / PUSH_DATASET / DEMO_VERSION, ignore_errors=True)
    with contextlib.redirect_stdout(io.StringIO()):
        tfds.dataset_builders.store_as_tfds_dataset(
            name=PUSH_DATASET,
            version=DEMO_VERSION,
            features=demo_features(image_size),
            split_datasets={"train": [(0, example)]},
            data_dir=str(out),
            disable_shuffling=True,
            description="RT-Cache PyBullet Panda: one expert push.",
        )
    spec = out / f"{PUSH_DATASET}.spec.json"
    spec.write_text(json.dumps({**DEMO_SPEC, "name": PUSH_DATASET, "notes": "one scripted push (anchoring)"}, indent=1))
    return out / PUSH_DATASET / DEMO_VERSION, spec
