"""Routing accuracy on the simulated evaluation's memory: the share of query frames whose own dataset
(the expert demos) is among the top m datasets, per camera view and router, in one run.

    .venv/bin/python bench/sim_routing.py [--root DIR] [--encoder pixels] [--trials 10] [--m 3] [--json]

The memory is the evaluation's (flows/evaluation/memory.py `prepare_memory`: Open-X fixtures as background,
the expert demos appended; reused when --root holds it). Queries are the frames a controller sees
under the test conditions (`trial_conditions`, the evaluation's seeds): each trial's scene rendered
from the view at every step of the expert's path to the goal (up to 30 actions)."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--root", default=None)
    p.add_argument("--encoder", default="pixels")
    p.add_argument("--model-dir", default=None)
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--m", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    from flows.evaluation.memory import eval_model_dir, prepare_memory
    from flows.server import ensure_api
    from runtime.memory import ROUTERS, Memory
    from sim.conditions import trial_conditions
    from sim.demos import DEMO_DATASET
    from sim.scene import MAX_ACTIONS, OBJECTS, VIEWS, PandaScene, expert_action
    from transforms.encoders import load_encoder, resolve_encoder

    root = a.root or tempfile.mkdtemp(prefix="rtcache-sim-routing-")
    ensure_api()
    model_dir = eval_model_dir(root, a.encoder, a.model_dir)
    prepare_memory(root, a.encoder, model_dir)
    mem = Memory.open(root, a.encoder)
    enc = load_encoder(resolve_encoder(a.encoder, model_dir), "cpu")
    scene = PandaScene()
    hits: dict[str, dict[str, list[bool]]] = {r: {v: [] for v in VIEWS} for r in ROUTERS}
    ranks: dict[str, dict[str, list[int]]] = {r: {v: [] for v in VIEWS} for r in ROUTERS}
    try:
        for view in VIEWS:
            for obj in OBJECTS:
                for trial in range(a.trials):
                    ee = scene.reset(trial_conditions(a.seed, view, obj, trial))
                    goal = scene.goal()
                    for _ in range(MAX_ACTIONS):
                        q = mem.check_query(enc.embed([scene.render(view)])[0], view)
                        for r in ROUTERS:
                            order = mem.top_datasets(q, 10**6, view, r)  # every dataset, ranked
                            rank = order.index(DEMO_DATASET) + 1
                            hits[r][view].append(rank <= a.m)
                            ranks[r][view].append(rank)
                        action = expert_action(ee, goal)
                        if np.linalg.norm(action) < 1e-3:
                            break
                        ee, stopped = scene.step(action)
                        if stopped:
                            break
    finally:
        scene.close()
    out = {
        "encoder": a.encoder,
        "m": a.m,
        "trials": a.trials,
        "datasets": len({d for d, _ in mem._cent_keys}),
        "routing_accuracy": {r: {v: round(float(np.mean(h)), 4) for v, h in hv.items()} for r, hv in hits.items()},
        "median_rank": {r: {v: float(np.median(x)) for v, x in rv.items()} for r, rv in ranks.items()},
        "frames_per_view": {v: len(hits[ROUTERS[0]][v]) for v in VIEWS},
    }
    if a.json:
        print(json.dumps(out))
    else:
        print(f"sim memory ({out['datasets']} datasets, encoder {a.encoder}), m={a.m}, frames per view {out['frames_per_view']}")
        for r in ROUTERS:
            print(
                f"{r:>12}: "
                + "  ".join(f"{v} {out['routing_accuracy'][r][v]:.3f} (median rank {out['median_rank'][r][v]:g})" for v in VIEWS)
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
