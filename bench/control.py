"""Per-decision latency of the retrieval controllers, RT-Cache's decision compute per episode relative
to VINN's, and the median completion time of each (simulated seconds to success plus the compute of
every decision up to it), measured in one run on the same trial conditions.

Prepares (or reuses, with --root) the evaluation memory: Open-X fixtures by `build_memory`, the
expert demos by `append_episodes`; the tiny random DINOv2+SigLIP models unless --model-dir.

--full-size-compute also times one decision's embedding with randomly initialised DINOv2 ViT-L/14 +
SigLIP so400m/14-384 (the real architectures: the real compute, meaningless vectors) and recomputes
each successful episode's completion time as if every decision had cost that: the episodes, their
decisions and simulated seconds are this run's; only the embedding's cost is swapped. That is the
regime the paper's speed claim is about (a real key is far slower than the tiny one).

    .venv/bin/python bench/control.py [--root DIR] [--encoder dinov2-siglip] [--trials 3] [--full-size-compute] [--json]"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "ERROR")

from bench._report import print_result


def full_size_embed_ms(frame, repeats: int = 3) -> float:
    """Median wall time (ms) to embed one frame with the full-size architectures, randomly initialised,
    timed inside the same one-BLAS-thread context as the decisions."""
    from lake.threads import one_blas_thread
    from transforms.encoders import load_encoder, resolve_encoder, write_full_size_random_models

    d = tempfile.mkdtemp(prefix="rtcache-full-size-")
    try:
        write_full_size_random_models(d)
        enc = load_encoder(resolve_encoder("dinov2-siglip", d), "cpu")
        with one_blas_thread():
            enc.embed([frame])  # warm-up
            times = []
            for _ in range(repeats):
                t = time.perf_counter()
                enc.embed([frame])
                times.append((time.perf_counter() - t) * 1e3)
    finally:
        shutil.rmtree(d, ignore_errors=True)
    return statistics.median(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default=None)
    p.add_argument("--encoder", default="dinov2-siglip")
    p.add_argument("--model-dir", default=None)
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--horizon", type=int, default=3)
    p.add_argument(
        "--full-size-compute",
        action="store_true",
        help="also report completion times with the full-size key's measured embedding cost",
    )
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    from prefect.testing.utilities import prefect_test_harness

    from flows.evaluation.config import EvalConfig
    from flows.evaluation.memory import eval_model_dir, load_runtime, prepare_memory
    from runtime.factory import make_controller
    from sim.conditions import trial_conditions
    from sim.rollout import run_episode
    from sim.scene import CAMERAS, OBJECTS, PandaScene

    root = a.root or tempfile.mkdtemp(prefix="rtcache-bench-control-")
    cfg = EvalConfig(encoder=a.encoder, model_dir=a.model_dir)
    cfg.model_dir = eval_model_dir(root, cfg.encoder, cfg.model_dir)
    with prefect_test_harness(server_startup_timeout=120):
        prepare_memory(root, cfg.encoder, cfg.model_dir)
    memory, records, encoder = load_runtime(root, cfg)
    scene = PandaScene(128)
    successes: dict[str, list] = {"rtcache": [], "vinn": []}
    seen: list = []  # the first episode's frames: the full-size timing embeds one of them
    totals = {
        "rtcache": {"render": 0.0, "embed": 0.0, "retrieve": 0.0, "fetch_snippet": 0.0, "decisions": 0, "episodes": 0},
        "vinn": {"render": 0.0, "embed": 0.0, "retrieve": 0.0, "fetch_snippet": 0.0, "decisions": 0, "episodes": 0},
    }
    try:
        for view in CAMERAS:  # the physical cameras (the README figures; the hand views are bench/sim_key's)
            ctrls = [
                make_controller(cfg.controller_spec("rtcache", view, a.horizon), memory, records, encoder),
                make_controller(cfg.controller_spec("vinn", view), memory, records, encoder),
            ]
            for obj in OBJECTS:
                for t in range(a.trials):
                    cond = trial_conditions(0, view, obj, t)
                    for c in ctrls:
                        ep = run_episode(scene, c, cond, view, frames_out=None if seen else seen)
                        tot = totals[c.name]
                        for k, v in ep.timing_ms.items():
                            tot[k] += v
                        tot["decisions"] += ep.decisions
                        tot["episodes"] += 1
                        if ep.completion_time_s is not None:
                            successes[c.name].append(ep)
    finally:
        scene.close()
    out: dict = {"encoder": cfg.encoder, "horizon": a.horizon, "episodes_each": totals["rtcache"]["episodes"]}
    per_episode = {}
    for name, tot in totals.items():
        d = max(tot["decisions"], 1)
        for k in ("render", "embed", "retrieve", "fetch_snippet"):
            out[f"{name}_{k}_ms_per_decision"] = round(tot[k] / d, 3)
        out[f"{name}_decisions_per_episode"] = round(tot["decisions"] / tot["episodes"], 2)
        per_episode[name] = (tot["embed"] + tot["retrieve"] + tot["fetch_snippet"]) / tot["episodes"]
        out[f"{name}_decision_compute_ms_per_episode"] = round(per_episode[name], 2)
    out["ratio_rtcache_to_vinn_compute_per_episode"] = round(per_episode["rtcache"] / per_episode["vinn"], 3)
    for name, eps in successes.items():
        out[f"{name}_successes"] = len(eps)
        out[f"{name}_median_completion_s"] = round(statistics.median(e.completion_time_s for e in eps), 4) if eps else None
    if successes["rtcache"] and successes["vinn"]:
        out["ratio_median_completion"] = round(out["rtcache_median_completion_s"] / out["vinn_median_completion_s"], 3)
    if a.full_size_compute:
        embed_ms = full_size_embed_ms(seen[0])
        out["full_size_embed_ms_per_decision"] = round(embed_ms, 1)
        for name, eps in successes.items():
            other = out[f"{name}_retrieve_ms_per_decision"] + out[f"{name}_fetch_snippet_ms_per_decision"]
            times = [e.sim_time_s + e.decisions_to_success * (embed_ms + other) / 1e3 for e in eps]
            out[f"{name}_median_completion_s_full_size_compute"] = round(statistics.median(times), 3) if times else None
        if successes["rtcache"] and successes["vinn"]:
            out["ratio_median_completion_full_size_compute"] = round(
                out["rtcache_median_completion_s_full_size_compute"] / out["vinn_median_completion_s_full_size_compute"], 3
            )
    print_result(out, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
