"""The paper's evaluation protocol in simulation: prepare the memory (background Open-X fixtures by
`build_memory`, expert demos by `append_episodes`), run RT-Cache and VINN over views x objects x
trials x horizons under test conditions that differ from the demos, and report metrics and plots.

Few-shot: the demos' dataset is in the memory. Zero-shot: the same memory with every dataset
recorded in the sim scene (the reach demos, and the push episode `rtcache anchor` appends) excluded
from retrieval (no in-domain frames at all)."""

from __future__ import annotations

import os
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from runtime.memory import ROUTERS
from runtime.sim import (HZ, MAX_ACTIONS, OBJECT_SPECS, OBJECTS, VIEWS, Conditions, PandaScene, check_choice,
                         classify, expert_action)
from schemas.errors import RTCacheError

PROTOCOLS = ("few-shot", "zero-shot")
CONTROLLERS = ("rtcache", "vinn")
OUTCOMES = ("success", "near_miss", "wrong_turn", "out_of_workspace")
STATE_FILE = "sim/memory.json"


@dataclass
class EvalConfig:
    protocol: str = "few-shot"
    views: Sequence[str] = VIEWS
    objects: Sequence[str] = OBJECTS
    trials: int = 3
    controllers: Sequence[str] = CONTROLLERS
    horizons: Sequence[int] = (1, 3, 5)
    seed: int = 0
    encoder: str = "dinov2-siglip"
    model_dir: Optional[str] = None
    mode: str = "hierarchical"
    m: int = 3
    k: int = 16
    vinn_k: int = 5
    choice: str = "best"
    router: str = "subcentroid"
    image_size: int = 128

    def check(self) -> None:
        check_choice("protocol", self.protocol, PROTOCOLS)
        for v in self.views:
            check_choice("view", v, VIEWS)
        for o in self.objects:
            check_choice("object", o, OBJECTS)
        for c in self.controllers:
            check_choice("controller", c, CONTROLLERS)
        check_choice("router", self.router, ROUTERS)
        if self.trials < 1 or any(h < 1 for h in self.horizons):
            raise RTCacheError("--trials and every horizon must be at least 1")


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


# --- memory ------------------------------------------------------------------------------------

def default_model_dir(root: str, encoder: str, model_dir: Optional[str]) -> Optional[str]:
    """Real weights from --model-dir / $RTCACHE_MODEL_DIR; else tiny random models written under ROOT."""
    if encoder == "pixels":
        return None
    given = model_dir or os.environ.get("RTCACHE_MODEL_DIR")
    if given:
        return given
    from transforms.encoders import write_tiny_models

    d = Path(root) / "sim" / "models"
    if not (d / ".complete").exists():
        write_tiny_models(str(d))
        (d / ".complete").write_text("tiny random models\n")
    return str(d)


def prepare_memory(root: str, encoder: str, model_dir: Optional[str], image_size: int = 128,
                   background_episodes: int = 2) -> dict[str, Any]:
    """Build what the evaluation needs under ROOT, reusing what is already there."""
    from catalog.versions import current_version
    from flows.append_episodes import append_episodes_flow
    from flows.build_memory import build_memory_flow
    from flows.embed import embed_flow
    from flows.index import index_flow
    from runtime.demos import DEMO_DATASET, few_shot_conditions, write_demos
    from transforms.fixtures import DEFAULT_DATASETS, write_fixtures

    steps: list[str] = []
    sim = Path(root) / "sim"
    v = current_version(root)
    if v is None:
        bg = sim / "background"
        write_fixtures(bg, DEFAULT_DATASETS, episodes=background_episodes, seed=0, image_size=64)
        build_memory_flow(sources=[str(bg / n) for n in DEFAULT_DATASETS], root=root, encoder=encoder,
                          model_dir=model_dir, sample_size=500, publish=False)
        steps.append("built background memory (Open-X fixtures)")
        v = current_version(root)
    if encoder not in v.artifacts.get("embeddings", {}):
        embed_flow(encoder=encoder, model_dir=model_dir, root=root)
        index_flow(root=root, encoder=encoder, sample_size=500)
        steps.append(f"embedded and indexed the memory with {encoder}")
        v = current_version(root)
    if DEMO_DATASET not in v.datasets:
        src, spec = write_demos(sim / "demos", few_shot_conditions(), image_size)
        append_episodes_flow(source=str(src), specs=[str(spec)], root=root, model_dir=model_dir, publish=False)
        steps.append("recorded the expert demos and appended them")
        v = current_version(root)
    if v.datasets.get(DEMO_DATASET, {}).get("frames", 0) == 0:
        raise RTCacheError(f"{root}: the memory holds no frames of {DEMO_DATASET}")
    return {"version": v.id, "steps": steps}


def load_runtime(root: str, cfg: EvalConfig, version: Optional[str] = None):
    from runtime.demos import DEMO_DATASET
    from runtime.memory import Memory
    from runtime.push import PUSH_DATASET
    from runtime.records import LakeRecordStore
    from transforms.embed import load_encoder
    from transforms.encoders import resolve_encoder

    memory = Memory(root, cfg.encoder, version)
    if cfg.protocol == "zero-shot":
        memory.exclude_datasets({DEMO_DATASET, PUSH_DATASET})
    records = LakeRecordStore(root, memory.version.id)
    encoder = load_encoder(resolve_encoder(cfg.encoder, cfg.model_dir), "cpu")
    return memory, records, encoder


# --- one episode -------------------------------------------------------------------------------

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
    d = np.linalg.norm(path[:, None, :] - reference[None, :, :], axis=2).min(axis=1)
    return length, float(d.mean())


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


def rollout(scene: PandaScene, controller, view: str, hit=None, keep_strip: int = 0,
            frames_out: Optional[list] = None) -> Rollout:
    """Render -> decide -> replay the decision's actions, until 30 actions, a hold-still decision
    (the demos end holding still) or a stop for leaving the workspace. `hit(ee)` marks success time."""
    from runtime.control import one_blas_thread

    ee = scene.ee.copy()
    r = Rollout([ee], 0, 0, False, 0.0, {"render": 0.0, "embed": 0.0, "retrieve": 0.0, "fetch_snippet": 0.0}, [], None)
    with one_blas_thread():
        while r.steps < MAX_ACTIONS and not r.stopped:
            t = time.perf_counter()
            img = scene.render(view)
            r.timing_ms["render"] += (time.perf_counter() - t) * 1e3
            if frames_out is not None:
                frames_out.append(img)
            dec = controller.decide(img)
            r.decisions += 1
            for k in ("embed", "retrieve", "fetch_snippet"):
                r.timing_ms[k] += dec.timing_ms[k]
                r.compute_ms += dec.timing_ms[k]
            if len(r.strip) < keep_strip:
                r.strip.append((img, dec.neighbours))
            if len(dec.actions) == 0 or np.all(np.linalg.norm(dec.actions, axis=1) < 1e-3):
                break
            for a in dec.actions[: MAX_ACTIONS - r.steps]:
                ee, r.stopped = scene.step(a)
                if r.stopped:
                    break
                r.steps += 1
                r.path.append(ee)
                if r.first_hit is None and hit is not None and hit(ee):
                    r.first_hit = (r.steps, r.compute_ms, r.decisions)
    return r


def run_episode(scene: PandaScene, controller, cond: Conditions, view: str, reference: Optional[np.ndarray] = None,
                keep_strip: int = 0, frames_out: Optional[list] = None) -> Episode:
    scene.reset(cond)
    goal = scene.goal()
    radius = OBJECT_SPECS[cond.obj].radius
    r = rollout(scene, controller, view, lambda ee: np.linalg.norm(ee - goal) <= radius, keep_strip, frames_out)
    outcome = classify(np.asarray(r.path[-1]), goal, radius, r.stopped)
    p = np.asarray(r.path)
    ref = reference if reference is not None else expert_path(scene, cond)
    length, dev = path_metrics(p, ref)
    sim_t = r.first_hit[0] / HZ if (outcome == "success" and r.first_hit) else None
    done_t = sim_t + r.first_hit[1] / 1e3 if sim_t is not None else None
    return Episode(getattr(controller, "name", "?"), getattr(controller, "horizon", 1), view, cond.obj, 0, outcome,
                   r.steps, r.decisions, sim_t, done_t, r.compute_ms, p.tolist(), goal.tolist(), length, dev, r.timing_ms, r.strip,
                   r.first_hit[2] if sim_t is not None else None)


def trial_conditions(seed: int, view: str, obj: str, trial: int) -> Conditions:
    """Reproducible by seed; the same conditions for every controller (a paired comparison)."""
    rng = np.random.default_rng([seed, VIEWS.index(view), OBJECTS.index(obj), trial])
    return Conditions.test_draw(obj, rng)


def nearest_demo_replay(cond: Conditions) -> bool:
    """Would replaying the one demo recorded nearest this placement (same object) succeed? The expert
    ends every demo at its grasp point (tested), so a replay of it ends there too: success iff that
    point is inside this trial's graspable region. The ceiling of any controller that ends where some
    single demo ended; beating it takes composing demos into a path none of them took."""
    demos = np.asarray([c.xy for c in Conditions.demo_grid(cond.obj)])
    return bool(np.linalg.norm(demos - np.asarray(cond.xy), axis=1).min() <= OBJECT_SPECS[cond.obj].radius)


def nearest_demo_rows(cfg: EvalConfig) -> list[dict[str, Any]]:
    """`nearest_demo_replay` over the grid's own trial conditions, per view x object and aggregated."""
    hits = {(v, o): [nearest_demo_replay(trial_conditions(cfg.seed, v, o, t)) for t in range(cfg.trials)]
            for v in cfg.views for o in cfg.objects}
    rows = []
    for v in [*cfg.views, "all"]:
        for o in [*cfg.objects, "all"]:
            sel = [h for (hv, ho), hs in hits.items() if v in ("all", hv) and o in ("all", ho) for h in hs]
            rows.append({"view": v, "object": o, "trials": len(sel), "success_rate": round(sum(sel) / len(sel), 4)})
    return rows


# --- the grid ----------------------------------------------------------------------------------

def run_grid(root: str, cfg: EvalConfig, version: Optional[str] = None) -> tuple[list[Episode], dict[str, Any]]:
    from runtime.control import RTCacheController, VINNController
    from runtime.demos import DEMO_DATASET

    memory, records, encoder = load_runtime(root, cfg, version)
    scene = PandaScene(cfg.image_size)
    episodes: list[Episode] = []
    try:
        for view in cfg.views:
            memory.check_camera(view)
            ctrls = []
            for c in cfg.controllers:
                if c == "rtcache":
                    ctrls += [RTCacheController(memory, records, encoder, view, h, cfg.mode, cfg.m, cfg.k, cfg.choice, cfg.router)
                              for h in cfg.horizons]
                elif cfg.protocol == "few-shot":
                    ctrls.append(VINNController(root, memory.version.id, encoder, cfg.encoder, view, DEMO_DATASET, cfg.vinn_k))
            for obj in cfg.objects:
                for t in range(cfg.trials):
                    cond = trial_conditions(cfg.seed, view, obj, t)
                    ref = expert_path(scene, cond)
                    for ctrl in ctrls:
                        ep = run_episode(scene, ctrl, cond, view, ref, keep_strip=4 if t == 0 else 0)
                        ep.trial = t
                        episodes.append(ep)
    finally:
        scene.close()
    return episodes, {"version": memory.version.id}


def _row(eps: list[Episode], controller: str, horizon: int, view: str, obj: str) -> dict[str, Any]:
    times = [e.completion_time_s for e in eps if e.completion_time_s is not None]
    return {
        "controller": controller, "horizon": horizon, "view": view, "object": obj, "trials": len(eps),
        "success_rate": round(sum(e.outcome == "success" for e in eps) / len(eps), 4) if eps else 0.0,
        "median_time_s": round(statistics.median(times), 4) if times else None,
        "outcomes": {o: sum(e.outcome == o for e in eps) for o in OUTCOMES},
        "mean_path_length_m": round(float(np.mean([e.path_length_m for e in eps])), 4) if eps else None,
        "mean_deviation_m": round(float(np.mean([e.deviation_m for e in eps])), 4) if eps else None,
        "mean_decisions": round(float(np.mean([e.decisions for e in eps])), 2) if eps else None,
        "mean_compute_ms": round(float(np.mean([e.compute_ms for e in eps])), 2) if eps else None,
    }


def summarise(episodes: list[Episode]) -> list[dict[str, Any]]:
    """Rows per controller x horizon x view x object, plus `all` aggregates per view, per object and overall."""
    rows = []
    keys = sorted({(e.controller, e.horizon) for e in episodes})
    views = sorted({e.view for e in episodes}, key=VIEWS.index)
    objs = sorted({e.obj for e in episodes}, key=OBJECTS.index)
    for c, h in keys:
        mine = [e for e in episodes if (e.controller, e.horizon) == (c, h)]
        for v in views + ["all"]:
            for o in objs + ["all"]:
                sel = [e for e in mine if (v == "all" or e.view == v) and (o == "all" or e.obj == o)]
                if sel:
                    rows.append(_row(sel, c, h, v, o))
    return rows


def evaluate(root: str, cfg: EvalConfig, out_dir: Optional[str] = None) -> dict[str, Any]:
    """Prepare the memory, run the grid, write the report; returns the JSON document."""
    cfg.check()
    t0 = time.perf_counter()
    cfg.model_dir = default_model_dir(root, cfg.encoder, cfg.model_dir)
    prep = prepare_memory(root, cfg.encoder, cfg.model_dir, cfg.image_size)
    t1 = time.perf_counter()
    episodes, info = run_grid(root, cfg)
    rows = summarise(episodes)
    doc = {"protocol": cfg.protocol, "seed": cfg.seed, "encoder": cfg.encoder,
           "tiny_random_weights": bool(cfg.model_dir and Path(cfg.model_dir, ".complete").exists()),
           "memory_version": info["version"], "rows": rows,
           "wall_s": {"prepare": round(t1 - t0, 2), "grid": round(time.perf_counter() - t1, 2)},
           "prepared": prep["steps"],
           # every option but those already above (and the local model path): a new field cannot be left out
           "config": {k: v for k, v in asdict(cfg).items() if k not in ("protocol", "seed", "encoder", "model_dir")}}
    if cfg.protocol == "few-shot":
        doc["nearest_demo_replay"] = nearest_demo_rows(cfg)
    if out_dir:
        from runtime.report import write_report

        doc["report"] = write_report(out_dir, doc, episodes, root, cfg)
    return doc
