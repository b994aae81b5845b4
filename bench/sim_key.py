"""Which retrieval key, and which state weight, on the simulated evaluation: RT-Cache (one horizon)
and VINN over the same trial conditions, for each protocol and each key in one run.

The memory is the evaluation's (flows/evaluation/memory.py `prepare_memory`: Open-X fixtures as
background, the expert demos appended, their end-effector positions kept as `steps.state`); it is
built once (or reused with --root). Every configuration then runs the grid in this process
(flows/evaluation/grid.py `run_grid`: the same controllers, rollout and trial conditions as
`rtcache eval`), so the figures differ only by the key. Use a seed no reported figure uses to pick
the weight, then report with other seeds.

    .venv/bin/python bench/sim_key.py [--encoder pixels] [--seed 100] [--trials 4] [--weights 0.5,1,2,4]
                                      [--protocols few-shot,paper] [--root DIR] [--json]"""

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


def main(argv=None) -> int:
    parser = sim_parser(__doc__, protocols="few-shot,paper")
    parser.add_argument("--weights", default="0.5,1,2,4", help="state weights to try with the image+state key")
    parser.add_argument("--choices", default="best", help="action choices to try: best, mean (paper eq. 5)")
    parser.add_argument("--keys", default="image,image+state", help="keys to try (image+state with every weight)")
    parser.add_argument("--controllers", default="rtcache,vinn")
    args = parser.parse_args(argv)
    from flows.evaluation.config import EvalConfig
    from flows.evaluation.grid import nearest_demo_rows, run_grid, summarise

    root, model_dir = prepared_memory(args, "rtcache-bench-sim-key-")
    weights = [float(w) for w in args.weights.split(",")]
    keys = [(key, weight) for key in args.keys.split(",") for weight in ([0.0] if key == "image" else weights)]
    configs = [(key, weight, choice) for key, weight in keys for choice in args.choices.split(",")]
    results = []
    for protocol in args.protocols.split(","):
        for key, weight, choice in configs:
            cfg = EvalConfig(
                protocol=protocol,
                views=args.views.split(","),
                controllers=args.controllers.split(","),
                choice=choice,
                trials=args.trials,
                horizons=[args.horizon],
                seed=args.seed,
                encoder=args.encoder,
                model_dir=model_dir,
                key=key,
                state_weight=weight,
            )
            cfg.check()
            started = time.perf_counter()
            episodes, _ = run_grid(root, cfg)
            rows = [r for r in summarise(episodes) if r["object"] == "all"]
            ceiling = {r["view"]: r["success_rate"] for r in nearest_demo_rows(cfg) if r["object"] == "all"}
            for r in rows:
                results.append(
                    {
                        "protocol": protocol,
                        "key": key,
                        "state_weight": weight,
                        "choice": choice,
                        "controller": r["controller"],
                        "view": r["view"],
                        "trials": r["trials"],
                        "success_rate": r["success_rate"],
                        "ci95": r["ci95"],
                        "ceiling": ceiling.get(r["view"]),
                        "median_time_s": r["median_time_s"],
                        "ended_at_a_demo_goal": r["ended_at_a_demo_goal"],
                    }
                )
            print(f"{protocol} {key} w {weight} {choice}: {time.perf_counter() - started:.0f} s", file=sys.stderr)
    if not args.json:
        for r in results:
            print(
                f"{r['protocol']:<9} {r['key']:<12} w {r['state_weight']:<4} {r['choice']:<5} {r['controller']:<8} {r['view']:<6} "
                f"{r['success_rate']:.2f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}] ceiling {r['ceiling']}"
                f" ended at a demo's goal {r['ended_at_a_demo_goal']}"
            )
    print_result(
        {
            "encoder": args.encoder,
            "seed": args.seed,
            "trials_per_view": 3 * args.trials,
            "configurations": len(configs),
            "rows": len(results),
        }
        if not args.json
        else {"encoder": args.encoder, "seed": args.seed, "trials_per_view": 3 * args.trials, "rows": results},
        args.json,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
