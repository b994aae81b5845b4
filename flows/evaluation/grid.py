"""The paper's evaluation protocol in simulation: prepare the memory (background Open-X fixtures by
`build_memory`, expert demos by `append_episodes`), run RT-Cache and VINN over views x objects x
trials x horizons under test conditions that differ from the demos, and report metrics and plots.

Few-shot: the demos' dataset is in the memory. Zero-shot: the same memory with every dataset
recorded in the sim scene (the reach demos, and the push episode `rtcache anchor` appends) excluded
from retrieval (no in-domain frames at all)."""

from __future__ import annotations

import statistics
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, Optional

import numpy as np

from flows.evaluation.behavior import BR_PARAMS, br_policy
from flows.evaluation.config import OUTCOMES, EvalConfig
from flows.evaluation.memory import ZERO_SHOT_EXCLUDED, eval_model_dir, load_runtime, prepare_memory
from flows.evaluation.report import write_report
from flows.evaluation.stats import overlap, rate_with_interval
from runtime.factory import make_controller
from sim.conditions import ends_at_a_demo_goal, nearest_demo_replay, trial_conditions
from sim.rollout import Episode, expert_path, run_episode
from sim.scene import OBJECTS, VIEWS, PandaScene
from transforms.behavior import BRParams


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


def _specs(cfg: EvalConfig, view: str, policy: Optional[str]) -> list:
    """The grid's controllers for one view: RT-Cache and BR at every horizon, VINN at 1; VINN and BR
    only where the demos are retrievable (zero-shot has none to average or to clone)."""
    specs = []
    for kind in cfg.controllers:
        if kind != "rtcache" and not cfg.with_demos:
            continue
        for horizon in cfg.horizons if kind != "vinn" else [1]:
            spec = cfg.controller_spec(kind, view, horizon)
            specs.append(replace(spec, policy=policy) if kind == "br" else spec)
    return specs


def run_grid(
    root: str, cfg: EvalConfig, version: Optional[str] = None, br_params: BRParams = BR_PARAMS
) -> tuple[list[Episode], dict[str, Any]]:
    """Every controller of `cfg` over its views x objects x trials (`br_params`: the BR baseline's,
    varied only by its tuning bench)."""
    make, check_camera, decided_on = _controllers(root, cfg, version)
    scene = PandaScene(cfg.image_size)
    episodes: list[Episode] = []
    trained: dict[str, dict[str, Any]] = {}
    try:
        for view in cfg.views:
            check_camera(view)
            policy = None
            if "br" in cfg.controllers and cfg.with_demos:
                policy, trained[view] = br_policy(root, decided_on, cfg.encoder, view, ZERO_SHOT_EXCLUDED, br_params)
            ctrls = [make(spec) for spec in _specs(cfg, view, policy)]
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
    return episodes, {"version": decided_on, "br": trained}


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


def _best(rows: list[dict[str, Any]], controller: str) -> Optional[dict[str, Any]]:
    """A controller's best horizon (ties: the shorter one)."""
    mine = [r for r in rows if r["controller"] == controller]
    return max(mine, key=lambda r: (r["success_rate"], -r["horizon"])) if mine else None


def comparisons(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per view (and overall): the best RT-Cache horizon against VINN and against BR's best horizon,
    and whether their 95% intervals overlap (when they do, this many trials does not separate them)."""
    out = []
    views = [r["view"] for r in rows if r["controller"] == "rtcache" and r["object"] == "all"]
    for view in dict.fromkeys(views):
        mine = [r for r in rows if r["view"] == view and r["object"] == "all"]
        best, vinn, br = _best(mine, "rtcache"), _best(mine, "vinn"), _best(mine, "br")
        if vinn is None and br is None:
            continue
        row: dict[str, Any] = {
            "view": view,
            "rtcache_horizon": best["horizon"],
            "rtcache": best["success_rate"],
            "rtcache_ci95": best["ci95"],
            "trials": best["trials"],
        }
        if vinn is not None:
            row.update(vinn=vinn["success_rate"], vinn_ci95=vinn["ci95"], intervals_overlap=overlap(best["ci95"], vinn["ci95"]))
        if br is not None:
            row.update(
                br_horizon=br["horizon"],
                br=br["success_rate"],
                br_ci95=br["ci95"],
                br_intervals_overlap=overlap(best["ci95"], br["ci95"]),
            )
        out.append(row)
    return out


def _decision_ms(episodes: list[Episode], controller: str) -> Optional[float]:
    mine = [e for e in episodes if e.controller == controller]
    decisions = sum(e.decisions for e in mine)
    return round(sum(e.compute_ms for e in mine) / decisions, 3) if decisions else None


def budget(episodes: list[Episode], info: dict[str, Any], storage: dict[str, int], cfg: EvalConfig) -> list[dict[str, Any]]:
    """The paper's compute and storage table, measured: per controller, gradient updates, training
    wall time, learned parameters, bytes it needs on disk at deployment, and decision compute (ms a
    decision: embedding + retrieval or policy). The frozen image encoder is shared by all three."""
    out = []
    for kind in cfg.controllers:
        row = {
            "controller": kind,
            "gradient_updates": 0,
            "train_wall_s": 0.0,
            "parameters": 0,
            "bytes_on_disk": storage.get(kind),
        }
        if kind == "br" and info.get("br"):
            trained = list(info["br"].values())  # one policy per view
            row.update(
                gradient_updates=sum(t["gradient_updates"] for t in trained),
                train_wall_s=round(sum(t["train_wall_s"] for t in trained), 2),
                parameters=sum(t["policy_parameters"] + t["vae_parameters"] for t in trained),
                bytes_on_disk=sum(t["policy_bytes"] for t in trained),
                policies=len(trained),
                cached=all(t.get("cached") for t in trained),
            )
        row["decision_ms"] = _decision_ms(episodes, kind)
        out.append(row)
    return out


def storage_bytes(root: str, version: str, encoder: str) -> dict[str, int]:
    """Bytes each controller reads at deployment: RT-Cache the memory's embeddings and index files
    for this encoder, VINN the demos' embeddings files (BR: its policy files, from the budget)."""
    from catalog.versions import get_version
    from sim.demos import DEMO_DATASET

    found = get_version(root, version)
    art = found.artifacts.embeddings.get(encoder)
    outputs = set(art.outputs) if art else set()
    embeddings = [e for e in found.files("embeddings") if e.path in outputs]
    artifacts = [e for e in found.artifact_files if f"/{encoder}/" in e.path]
    return {
        "rtcache": sum(e.bytes for e in embeddings) + sum(e.bytes for e in artifacts),
        "vinn": sum(e.bytes for e in embeddings if e.dataset == DEMO_DATASET),
    }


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
    doc["budget"] = budget(episodes, info, storage_bytes(root, info["version"], cfg.encoder), cfg) if not cfg.server else []
    if cfg.with_demos:
        doc["nearest_demo_replay"] = nearest_demo_rows(cfg)
    if out_dir:
        doc["report"] = write_report(out_dir, doc, episodes, root, cfg)
    return doc
