"""Trial conditions: where each test object stands, reproducibly by seed, and the one-demo replay
ceiling those placements imply. The same conditions go to every controller (a paired comparison)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from sim.scene import OBJECT_SPECS, OBJECTS, TABLE_Z, Conditions, camera_index

PLACEMENTS = ("uniform", "demo_spots")
SPOT_OFFSET_M = 0.02  # demo_spots: each axis off the demo's spot by up to this (the paper's hand re-set)
DEMO_END_M = 0.015  # an episode ending this close to a demo's grasp point ended where that demo did


def trial_conditions(seed: int, view: str, obj: str, trial: int, placement: str = "uniform") -> Conditions:
    """Reproducible by seed; the same conditions for every controller (a paired comparison).
    `uniform`: anywhere on the placement area; `demo_spots`: the demos' spots in a seeded order
    (each spot once before any twice), a few cm off, any yaw, cameras jittered. A hand view gets its
    fixed camera's conditions, so the two are compared on the same placements."""
    camera = camera_index(view)
    rng = np.random.default_rng([seed, camera, OBJECTS.index(obj), trial])
    if placement == "uniform":
        return Conditions.test_draw(obj, rng)
    if placement != "demo_spots":
        raise ValueError(f"unknown placement {placement!r} ({', '.join(PLACEMENTS)})")
    spots = Conditions.demo_grid(obj)
    order = np.random.default_rng([seed, camera, OBJECTS.index(obj)]).permutation(len(spots))
    return Conditions.near(spots[order[trial % len(spots)]], rng, SPOT_OFFSET_M)


def nearest_demo_replay(cond: Conditions) -> bool:
    """Would replaying the one demo recorded nearest this placement (same object) succeed? The expert
    ends every demo at its grasp point (tested), so a replay of it ends there too: success iff that
    point is inside this trial's graspable region. The ceiling of any controller that ends where some
    single demo ended; beating it takes composing demos into a path none of them took."""
    demos = np.asarray([c.xy for c in Conditions.demo_grid(cond.obj)])
    return bool(np.linalg.norm(demos - np.asarray(cond.xy), axis=1).min() <= OBJECT_SPECS[cond.obj].radius)


def demo_goals(obj: str) -> np.ndarray:
    """The grasp points where the demos of `obj` end ([9, 3])."""
    height = TABLE_Z + OBJECT_SPECS[obj].grasp_height
    return np.asarray([[c.xy[0], c.xy[1], height] for c in Conditions.demo_grid(obj)])


def ends_at_a_demo_goal(obj: str, final: Sequence[float]) -> bool:
    """Did an episode end where some demo of `obj` ended? A controller that replays one demo to its
    end always does (and is held to the one-demo ceiling); one that composes demos ends elsewhere."""
    return bool(np.linalg.norm(demo_goals(obj) - np.asarray(final, np.float64)[:3], axis=1).min() <= DEMO_END_M)


def few_shot_conditions(objects: Sequence[str] = OBJECTS) -> list[Conditions]:
    """The few-shot demos: each object at each of the 9 grid placements."""
    return [c for o in objects for c in Conditions.demo_grid(o)]
