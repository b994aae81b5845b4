"""The paper's evaluation protocol in simulation: prepare the memory (background Open-X fixtures by
`build_memory`, expert demos by `append_episodes`), run RT-Cache and VINN over views x objects x
trials x horizons under test conditions that differ from the demos, and report metrics and plots.

Few-shot: the demos' dataset is in the memory. Zero-shot: the same memory with every dataset
recorded in the sim scene (the reach demos, and the push episode `rtcache anchor` appends) excluded
from retrieval (no in-domain frames at all)."""

from __future__ import annotations

import statistics
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Optional

import numpy as np

from flows.evaluation.config import OUTCOMES, EvalConfig
from flows.evaluation.memory import ZERO_SHOT_EXCLUDED, eval_model_dir, load_runtime, prepare_memory
from flows.evaluation.report import write_report
from flows.evaluation.stats import overlap, rate_with_interval
from runtime.factory import make_controller
from sim.conditions import ends_at_a_demo_goal, nearest_demo_replay, trial_conditions
from sim.rollout import Episode, expert_path, run_episode
from sim.scene import OBJECTS, VIEWS, PandaScene


def nearest_demo_rows(cfg: EvalConfig) -> list[dict[str, Any]]:
    """`nearest_demo_replay` over the grid's own trial conditions, per view x object and aggregated."""
    hits = {
        (view, obj): [nearest_demo_replay(trial_conditions(cfg.seed, view, obj, t, cfg.placement)) for t in range(cfg.trials)]
        for view in cfg.views
        for obj in cfg.objects
    }
    rows = []
    for view in [*cfg.views, "all"]:
        for obj in [*cfg.objects, "all"]:
            sel = [h for (hv, ho), hs in hits.items() if view in ("all", hv) and obj in ("all", ho) for h in hs]
            rows.append({"view": view, "object": obj, "trials": len(sel), **rate_with_interval(sum(sel), len(sel))})
    return rows


def _controllers(root: str, cfg: EvalConfig, version: Optional[str]):
    """(make(spec) -> controller, check(view), the version decided on): in-process, or through the
    server at cfg.server (the same specs; zero-shot's exclusions travel with each request)."""
    if cfg.server:
        import os

        from serve.client import RemoteController, ServeClient

        client = ServeClient(cfg.server, token=os.environ.get("RTCACHE_SERVE_TOKEN"))
        exclude = sorted(ZERO_SHOT_EXCLUDED) if cfg.protocol == "zero-shot" else ()
        served = client.request("health")["version"]
        return (lambda spec: RemoteController(client, spec, exclude, version)), (lambda view: None), version or served
    memory, records, encoder = load_runtime(root, cfg, version)
    return (lambda spec: make_controller(spec, memory, records, encoder)), memory.check_camera, memory.version.id


def run_grid(root: str, cfg: EvalConfig, version: Optional[str] = None) -> tuple[list[Episode], dict[str, Any]]:
    make, check_camera, decided_on = _controllers(root, cfg, version)
    scene = PandaScene(cfg.image_size)
    episodes: list[Episode] = []
    try:
        for view in cfg.views:
            check_camera(view)
            specs = [
                cfg.controller_spec(kind, view, horizon)
                for kind in cfg.controllers
                for horizon in (cfg.horizons if kind == "rtcache" else [1])
                if kind == "rtcache" or cfg.with_demos
            ]  # VINN has no demos to average in zero-shot
            ctrls = [make(spec) for spec in specs]
            for obj in cfg.objects:
                for trial in range(cfg.trials):
                    cond = trial_conditions(cfg.seed, view, obj, trial, cfg.placement)
                    ref = expert_path(scene, cond)
                    for ctrl in ctrls:
                        episode = run_episode(scene, ctrl, cond, view, ref, keep_strip=4 if trial == 0 else 0)
                        episode.trial = trial
                        episodes.append(episode)
    finally:
        scene.close()
    return episodes, {"version": decided_on}


def _row(eps: list[Episode], controller: str, horizon: int, view: str, obj: str) -> dict[str, Any]:
    times = [e.completion_time_s for e in eps if e.completion_time_s is not None]
    return {
        "controller": controller,
        "horizon": horizon,
        "view": view,
        "object": obj,
        "trials": len(eps),
        **rate_with_interval(sum(e.outcome == "success" for e in eps), len(eps)),
        "median_time_s": round(statistics.median(times), 4) if times else None,
        "outcomes": {o: sum(e.outcome == o for e in eps) for o in OUTCOMES},
        "mean_path_length_m": round(float(np.mean([e.path_length_m for e in eps])), 4) if eps else None,
        "mean_deviation_m": round(float(np.mean([e.deviation_m for e in eps])), 4) if eps else None,
        "mean_decisions": round(float(np.mean([e.decisions for e in eps])), 2) if eps else None,
        # the share that ended where some demo ended: replaying one demo to its end rather than composing
        "ended_at_a_demo_goal": round(float(np.mean([ends_at_a_demo_goal(e.obj, e.path[-1]) for e in eps])), 4) if eps else None,
        "mean_compute_ms": round(float(np.mean([e.compute_ms for e in eps])), 2) if eps else None,
    }


def summarise(episodes: list[Episode]) -> list[dict[str, Any]]:
    """Rows per controller x horizon x view x object, plus `all` aggregates per view, per object and overall."""
    rows = []
    keys = sorted({(e.controller, e.horizon) for e in episodes})
    views = sorted({e.view for e in episodes}, key=VIEWS.index)
    objs = sorted({e.obj for e in episodes}, key=OBJECTS.index)
    for controller, horizon in keys:
        mine = [e for e in episodes if (e.controller, e.horizon) == (controller, horizon)]
        for view in views + ["all"]:
            for obj in objs + ["all"]:
                sel = [e for e in mine if (view == "all" or e.view == view) and (obj == "all" or e.obj == obj)]
                if sel:
                    rows.append(_row(sel, controller, horizon, view, obj))
    return rows


def comparisons(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per view (and overall): the best RT-Cache horizon against VINN, and whether their 95%
    intervals overlap (when they do, this many trials does not separate the two)."""
    out = []
    for view in [r["view"] for r in rows if r["controller"] == "vinn" and r["object"] == "all"]:
        mine = [r for r in rows if r["view"] == view and r["object"] == "all"]
        vinn = next(r for r in mine if r["controller"] == "vinn")
        ours = [r for r in mine if r["controller"] == "rtcache"]
        if not ours:
            continue
        best = max(ours, key=lambda r: (r["success_rate"], -r["horizon"]))
        out.append(
            {
                "view": view,
                "rtcache_horizon": best["horizon"],
                "rtcache": best["success_rate"],
                "rtcache_ci95": best["ci95"],
                "vinn": vinn["success_rate"],
                "vinn_ci95": vinn["ci95"],
                "trials": best["trials"],
                "intervals_overlap": overlap(best["ci95"], vinn["ci95"]),
            }
        )
    return out


def evaluate(root: str, cfg: EvalConfig, out_dir: Optional[str] = None) -> dict[str, Any]:
    """Prepare the memory, run the grid, write the report; returns the JSON document."""
    cfg.check()
    t0 = time.perf_counter()
    cfg.model_dir = eval_model_dir(root, cfg.encoder, cfg.model_dir)
    prep = prepare_memory(root, cfg.encoder, cfg.model_dir, cfg.image_size)
    t1 = time.perf_counter()
    episodes, info = run_grid(root, cfg)
    rows = summarise(episodes)
    doc = {
        "protocol": cfg.protocol,
        "seed": cfg.seed,
        "encoder": cfg.encoder,
        "tiny_random_weights": bool(cfg.model_dir and Path(cfg.model_dir, ".complete").exists()),
        "memory_version": info["version"],
        "rows": rows,
        "wall_s": {"prepare": round(t1 - t0, 2), "grid": round(time.perf_counter() - t1, 2)},
        "prepared": prep["steps"],
        # every option but those already above (and the local model path): a new field cannot be left out
        "config": {k: v for k, v in asdict(cfg).items() if k not in ("protocol", "seed", "encoder", "model_dir")},
    }
    doc["comparisons"] = comparisons(rows)
    if cfg.with_demos:
        doc["nearest_demo_replay"] = nearest_demo_rows(cfg)
    if out_dir:
        doc["report"] = write_report(out_dir, doc, episodes, root, cfg)
    return doc
