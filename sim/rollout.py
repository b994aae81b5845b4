"""One episode of a controller in a scene: render -> decide -> replay the decided actions, with its
path, outcome and timings. Controllers are taken by duck type (`decide(image, state) -> Decision`,
`state` the end-effector position, which a controller may ignore)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from lake.threads import one_blas_thread
from sim.scene import HZ, MAX_ACTIONS, OBJECT_SPECS, Conditions, PandaScene, classify, expert_action


@dataclass
class Episode:
    controller: str
    horizon: int
    view: str
    obj: str
    trial: int
    outcome: str
    steps: int
    decisions: int
    sim_time_s: Optional[float]
    completion_time_s: Optional[float]
    compute_ms: float
    path: list[list[float]]
    goal: list[float]
    path_length_m: float
    deviation_m: float
    timing_ms: dict[str, float] = field(default_factory=dict)
    strip: list[tuple] = field(default_factory=list)
    decisions_to_success: Optional[int] = None  # decisions made up to the first step inside the region
    confidences: list[dict] = field(default_factory=list)  # each retrieval decision's confidence (runtime/confidence.py)
    fallbacks: int = 0  # decisions taken by the fallback controller (`--fallback vinn`)


def expert_path(scene: PandaScene, cond: Conditions) -> np.ndarray:
    ee = scene.reset(cond)
    goal = scene.goal()
    path = [ee]
    for _ in range(MAX_ACTIONS):
        if np.linalg.norm(goal - ee) < 1e-3:
            break
        ee, _ = scene.step(expert_action(ee, goal))
        path.append(ee)
    return np.asarray(path)


def path_metrics(path: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """(length of the path, its mean distance to the nearest point of the reference path)."""
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0
    distances = np.linalg.norm(path[:, None, :] - reference[None, :, :], axis=2).min(axis=1)
    return length, float(distances.mean())


@dataclass
class Rollout:
    """What a controller did in one episode, whatever the task."""

    path: list
    steps: int
    decisions: int
    stopped: bool
    compute_ms: float
    timing_ms: dict[str, float]
    strip: list
    first_hit: Optional[tuple[int, float, int]]  # (steps, compute ms, decisions) when `hit` first held
    abstained: bool = False  # the controller handed over (below its confidence threshold)
    confidences: list = field(default_factory=list)
    fallbacks: int = 0


def rollout(
    scene: PandaScene, controller, view: str, hit=None, keep_strip: int = 0, frames_out: Optional[list] = None
) -> Rollout:
    """Render -> decide -> replay the decision's actions, until 30 actions, a hold-still decision
    (the demos end holding still) or a stop for leaving the workspace. `hit(ee)` marks success time."""
    ee = scene.ee.copy()
    result = Rollout([ee], 0, 0, False, 0.0, {"render": 0.0, "embed": 0.0, "retrieve": 0.0, "fetch_snippet": 0.0}, [], None)
    with one_blas_thread():
        while result.steps < MAX_ACTIONS and not result.stopped:
            started = time.perf_counter()
            img = scene.render(view)
            result.timing_ms["render"] += (time.perf_counter() - started) * 1e3
            if frames_out is not None:
                frames_out.append(img)
            dec = controller.decide(img, scene.ee.copy())  # the frame and the end-effector position now
            result.decisions += 1
            for k in ("embed", "retrieve", "fetch_snippet"):
                result.timing_ms[k] += dec.timing_ms[k]
                result.compute_ms += dec.timing_ms[k]
            if len(result.strip) < keep_strip:
                result.strip.append((img, dec.neighbours))
            if dec.confidence is not None:
                result.confidences.append(dict(dec.confidence))
            result.fallbacks += int(dec.fell_back)
            if dec.abstained:  # hold or stop: the sim has nobody to hand over to, so the episode ends here
                result.abstained = True
                break
            if len(dec.actions) == 0 or np.all(np.linalg.norm(dec.actions, axis=1) < 1e-3):
                break
            for action in dec.actions[: MAX_ACTIONS - result.steps]:
                ee, result.stopped = scene.step(action)
                if result.stopped:
                    break
                result.steps += 1
                result.path.append(ee)
                if result.first_hit is None and hit is not None and hit(ee):
                    result.first_hit = (result.steps, result.compute_ms, result.decisions)
    return result


def run_episode(
    scene: PandaScene,
    controller,
    cond: Conditions,
    view: str,
    reference: Optional[np.ndarray] = None,
    keep_strip: int = 0,
    frames_out: Optional[list] = None,
) -> Episode:
    scene.reset(cond)
    goal = scene.goal()
    radius = OBJECT_SPECS[cond.obj].radius
    result = rollout(scene, controller, view, lambda ee: np.linalg.norm(ee - goal) <= radius, keep_strip, frames_out)
    outcome = classify(np.asarray(result.path[-1]), goal, radius, result.stopped)
    if result.abstained and outcome != "success":
        outcome = "abstained"
    path_array = np.asarray(result.path)
    ref = reference if reference is not None else expert_path(scene, cond)
    length, dev = path_metrics(path_array, ref)
    sim_t = result.first_hit[0] / HZ if (outcome == "success" and result.first_hit) else None
    done_t = sim_t + result.first_hit[1] / 1e3 if sim_t is not None else None
    return Episode(
        getattr(controller, "name", "?"),
        getattr(controller, "horizon", 1),
        view,
        cond.obj,
        0,
        outcome,
        result.steps,
        result.decisions,
        sim_t,
        done_t,
        result.compute_ms,
        path_array.tolist(),
        goal.tolist(),
        length,
        dev,
        result.timing_ms,
        result.strip,
        result.first_hit[2] if sim_t is not None else None,
        result.confidences,
        result.fallbacks,
    )
