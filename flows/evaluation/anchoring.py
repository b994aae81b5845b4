"""Single-episode anchoring (the paper's Fig. 6) as an evaluation: the push task with no push data
in the memory, then one expert push appended through the append flow and the same trials run again."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from flows.append_episodes import append_episodes_flow
from flows.evaluation.memory import load_runtime, prepare_memory
from runtime.factory import make_controller
from sim.demos import write_push_demo
from sim.push import BLOCK_START, PUSH_DATASET, TARGET, PushConditions, expert_push_actions, in_fresh_push_scene, run_push
from sim.scene import camera_index


def anchoring(root: str, cfg, views: Sequence[str], trials: int = 3) -> dict:
    """Before (push data hidden) and after (one expert push appended) for each view and trial."""

    prepare_memory(root, cfg.encoder, cfg.model_dir, cfg.image_size)
    src, spec = write_push_demo(Path(root) / "sim" / "push", cfg.image_size)
    appended = append_episodes_flow(source=str(src), specs=[str(spec)], root=root, model_dir=cfg.model_dir, publish=False)
    results = []
    ref = np.asarray(in_fresh_push_scene(cfg.image_size, lambda s: expert_push_actions(s, PushConditions())[2]))
    for phase in ("before", "after"):
        memory, records, encoder = load_runtime(root, cfg)
        if phase == "before":
            memory.exclude_datasets({PUSH_DATASET})
        for view in views:
            ctrl = make_controller(cfg.controller_spec("rtcache", view, cfg.horizons[0]), memory, records, encoder)
            for trial in range(trials):
                cond = PushConditions.test_draw(np.random.default_rng([cfg.seed, camera_index(view), trial, 7]))
                outcome = in_fresh_push_scene(
                    cfg.image_size, lambda scene, ctrl=ctrl, cond=cond, view=view: run_push(scene, ctrl, cond, view, ref)
                )
                results.append({"phase": phase, "view": view, "trial": trial, **outcome})
    summary = []
    for phase in ("before", "after"):
        for view in list(views) + ["all"]:
            sel = [outcome for outcome in results if outcome["phase"] == phase and (view == "all" or outcome["view"] == view)]
            summary.append(
                {
                    "phase": phase,
                    "view": view,
                    "trials": len(sel),
                    "median_block_to_target_m": round(float(np.median([outcome["block_to_target_m"] for outcome in sel])), 4),
                    "median_deviation_m": round(float(np.median([outcome["deviation_m"] for outcome in sel])), 4),
                }
            )
    return {
        "task": "push",
        "encoder": cfg.encoder,
        "horizon": cfg.horizons[0],
        "seed": cfg.seed,
        "appended_version": appended["version"],
        "start_distance_m": round(math.dist(BLOCK_START, TARGET), 4),
        "summary": summary,
        "trials": results,
    }
