"""Per-decision latency of the retrieval controllers, and RT-Cache's decision compute per episode
relative to VINN's, measured in one run on the same trial conditions.

Prepares (or reuses, with --root) the evaluation memory: Open-X fixtures by `build_memory`, the
expert demos by `append_episodes`; the tiny random DINOv2+SigLIP models unless --model-dir.

    .venv/bin/python bench/control.py [--root DIR] [--encoder dinov2-siglip] [--trials 3] [--json]"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "ERROR")

from bench._report import print_result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default=None)
    p.add_argument("--encoder", default="dinov2-siglip")
    p.add_argument("--model-dir", default=None)
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--horizon", type=int, default=3)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    from prefect.testing.utilities import prefect_test_harness

    from runtime.control import RTCacheController, VINNController
    from runtime.demos import DEMO_DATASET
    from runtime.evaluate import EvalConfig, default_model_dir, load_runtime, prepare_memory, run_episode, trial_conditions
    from runtime.sim import OBJECTS, VIEWS, PandaScene

    root = a.root or tempfile.mkdtemp(prefix="rtcache-bench-control-")
    cfg = EvalConfig(encoder=a.encoder, model_dir=a.model_dir)
    cfg.model_dir = default_model_dir(root, cfg.encoder, cfg.model_dir)
    with prefect_test_harness(server_startup_timeout=120):
        prepare_memory(root, cfg.encoder, cfg.model_dir)
    memory, records, encoder = load_runtime(root, cfg)
    scene = PandaScene(128)
    totals = {"rtcache": {"render": 0.0, "embed": 0.0, "retrieve": 0.0, "fetch_snippet": 0.0, "decisions": 0, "episodes": 0},
              "vinn": {"render": 0.0, "embed": 0.0, "retrieve": 0.0, "fetch_snippet": 0.0, "decisions": 0, "episodes": 0}}
    try:
        for view in VIEWS:
            ctrls = [RTCacheController(memory, records, encoder, view, a.horizon),
                     VINNController(root, memory.version.id, encoder, cfg.encoder, view, DEMO_DATASET)]
            for obj in OBJECTS:
                for t in range(a.trials):
                    cond = trial_conditions(0, view, obj, t)
                    for c in ctrls:
                        ep = run_episode(scene, c, cond, view)
                        tot = totals[c.name]
                        for k, v in ep.timing_ms.items():
                            tot[k] += v
                        tot["decisions"] += ep.decisions
                        tot["episodes"] += 1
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
    print_result(out, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
