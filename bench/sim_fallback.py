"""The confidence-aware fallback on the simulated evaluation: which confidence separates in-domain
from out-of-domain decisions, and what the fallback does to each protocol.

1. Without a fallback, RT-Cache's grid under `few-shot` (the demos retrievable: in-domain) and
   `zero-shot` (every sim dataset hidden: out-of-domain) on the same memory; every decision's
   confidence (runtime/confidence.py) is recorded. Printed: each measure's ROC AUC (margin,
   p-value, raw best score, top-K agreement), over all decisions and over first decisions only, the
   share of in-domain decisions and episodes below each threshold tried, and the gap (the lowest
   in-domain margin, the highest zero-shot one).
2. With `--fallback stop` at each threshold: success, abstentions and outcomes per protocol (few-shot,
   paper, zero-shot), next to the same trials without the fallback (a paired comparison).

Pick the threshold on a tuning seed (100), report it on others. The memory is the evaluation's
(`prepare_memory`), built once or reused with --root; everything runs in this process through
`run_grid`, exactly as `rtcache eval` does.

    .venv/bin/python bench/sim_fallback.py [--encoder pixels] [--seed 100] [--trials 4]
                                           [--thresholds 0,-1,-2] [--views wrist,side,front] [--root DIR] [--json]"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "ERROR")

from bench._report import print_result
from bench._sim import prepared_memory, sim_parser

MEASURES = ("margin", "p_value", "score", "agreement")


def _grid(root, args, model_dir, protocol, fallback="none", threshold=0.0):
    from flows.evaluation.config import EvalConfig
    from flows.evaluation.grid import run_grid, summarise

    cfg = EvalConfig(
        protocol=protocol,
        views=args.views.split(","),
        controllers=["rtcache"],
        trials=args.trials,
        horizons=[args.horizon],
        seed=args.seed,
        encoder=args.encoder,
        model_dir=model_dir,
        key=args.key,
        fallback=fallback,
        min_confidence=threshold,
    )
    cfg.check()
    started = time.perf_counter()
    episodes, _ = run_grid(root, cfg)
    print(f"{protocol} fallback {fallback} min confidence {threshold}: {time.perf_counter() - started:.0f} s", file=sys.stderr)
    rows = {r["view"]: r for r in summarise(episodes) if r["object"] == "all"}
    return episodes, rows


def _value(confidence, measure, missing):
    value = confidence[measure]
    return missing if value is None else float(value)


def _values(episodes, measure, first_only=False, missing=-1e9):
    """Every decision's value of one measure (an uncalibrated partition: `missing`, below all)."""
    return [_value(c, measure, missing) for e in episodes for c in (e.confidences[:1] if first_only else e.confidences)]


def separation(inside, outside) -> dict:
    from runtime.confidence import roc_auc

    return {
        f"auc_{m}{'_first' if first else ''}": round(roc_auc(_values(inside, m, first), _values(outside, m, first)), 4)
        for m in MEASURES
        for first in (False, True)
    }


def below(episodes, threshold) -> dict:
    """Shares of decisions and of episodes with a margin under the threshold (what the fallback acts on)."""
    values = _values(episodes, "margin", missing=float("-inf"))
    per_episode = [any(_value(c, "margin", float("-inf")) < threshold for c in e.confidences) for e in episodes]
    return {
        "lowest_margin": round(min(values), 4) if values else None,
        "decisions_below": round(sum(v < threshold for v in values) / max(len(values), 1), 4),
        "episodes_below": round(sum(per_episode) / max(len(per_episode), 1), 4),
    }


def main(argv=None) -> int:
    parser = sim_parser(__doc__, protocols="few-shot,paper,zero-shot")
    parser.add_argument("--key", default="image")
    parser.add_argument("--thresholds", default="0,-1,-2", help="--min-confidence values to try")
    parser.add_argument("--fallback", default="stop", help="the fallback of part 2 (hold or stop: both abstain)")
    args = parser.parse_args(argv)
    root, model_dir = prepared_memory(args, "rtcache-bench-sim-fallback-")
    thresholds = [float(a) for a in args.thresholds.split(",")]
    base = {p: _grid(root, args, model_dir, p) for p in args.protocols.split(",")}
    result = {"encoder": args.encoder, "seed": args.seed, "key": args.key, "trials_per_view": 3 * args.trials}
    if "few-shot" in base and "zero-shot" in base:
        result["separation"] = separation(base["few-shot"][0], base["zero-shot"][0])
    result["in_domain_below"] = {str(t): {p: below(base[p][0], t) for p in base if p != "zero-shot"} for t in thresholds}
    if "zero-shot" in base:
        out = _values(base["zero-shot"][0], "margin", missing=float("-inf"))
        result["zero_shot_highest_margin"] = round(max(out), 4) if out else None
    rows = []
    for threshold in thresholds:
        for protocol, (_, plain) in base.items():
            _, fell = _grid(root, args, model_dir, protocol, args.fallback, threshold)
            for view, r in fell.items():
                n = r["trials"]
                rows.append(
                    {
                        "min_confidence": threshold,
                        "protocol": protocol,
                        "view": view,
                        "trials": n,
                        "success_plain": plain[view]["success_rate"],
                        "ci95_plain": plain[view]["ci95"],
                        "success": r["success_rate"],
                        "ci95": r["ci95"],
                        "abstained": round(r["outcomes"]["abstained"] / n, 4),
                        "outcomes": r["outcomes"],
                        "outcomes_plain": plain[view]["outcomes"],
                    }
                )
    result["rows"] = rows
    if not args.json:
        for r in rows:
            print(
                f"min confidence {r['min_confidence']:<5} {r['protocol']:<9} {r['view']:<10} success {r['success_plain']:.2f} -> {r['success']:.2f} "
                f"[{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}] abstained {r['abstained']:.2f} outcomes {r['outcomes']}"
            )
        result.pop("rows")
    print_result(result, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
