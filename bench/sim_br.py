"""Tuning the Behavior Retrieval baseline (beta, latent size, retrieved fraction, prior weight,
epochs) on the tuning seed only: each variant changes one hyper-parameter of the default
(flows/evaluation/behavior.py BR_PARAMS); each is trained (and cached under ROOT/sim/br) and run
through `run_grid` on the same trial conditions as RT-Cache and VINN, so a variant's figures are a
paired comparison with the default's. Report the chosen one on other seeds (bench/sim_key.py
--controllers rtcache,vinn,br).

    .venv/bin/python bench/sim_br.py [--encoder pixels] [--seed 100] [--trials 4] [--protocols few-shot,paper]
                                     [--variants default,beta=0.1,...] [--root DIR] [--json]"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "ERROR")

from bench._report import print_result
from bench._sim import prepared_memory, sim_parser

VARIANTS = (
    "default,beta=0.1,beta=2,latent=4,latent=16,retrieved_fraction=0,retrieved_fraction=0.1,retrieved_fraction=0.5,"
    "prior_weight=1,bc_epochs=50,bc_epochs=300"
)


def variant(spec: str, base):
    """`default`, `name=value`, or several joined by `+` (latent=4+prior_weight=1)."""
    if spec == "default":
        return base
    for part in spec.split("+"):
        name, value = part.split("=")
        kind = type(getattr(base, name))
        base = replace(base, **{name: kind(float(value)) if kind is int else kind(value)})
    return base


def main(argv=None) -> int:
    parser = sim_parser(__doc__, protocols="few-shot,paper")
    parser.add_argument("--variants", default=VARIANTS)
    args = parser.parse_args(argv)
    from flows.evaluation.behavior import BR_PARAMS
    from flows.evaluation.config import EvalConfig
    from flows.evaluation.grid import run_grid, summarise

    root, model_dir = prepared_memory(args, "rtcache-bench-sim-br-")
    rows = []
    for spec in args.variants.split(","):
        params = variant(spec, BR_PARAMS)
        for protocol in args.protocols.split(","):
            cfg = EvalConfig(
                protocol=protocol,
                views=args.views.split(","),
                controllers=["br"],
                trials=args.trials,
                horizons=[args.horizon],
                seed=args.seed,
                encoder=args.encoder,
                model_dir=model_dir,
            )
            cfg.check()
            started = time.perf_counter()
            episodes, info = run_grid(root, cfg, br_params=params)
            train_s = sum(t["train_wall_s"] for t in info["br"].values())
            for r in summarise(episodes):
                if r["object"] == "all":
                    rows.append(
                        {
                            "variant": spec,
                            "protocol": protocol,
                            "view": r["view"],
                            "success_rate": r["success_rate"],
                            "ci95": r["ci95"],
                            "outcomes": r["outcomes"],
                            "train_wall_s": round(train_s, 1),
                        }
                    )
            print(f"{spec} {protocol}: {time.perf_counter() - started:.0f} s", file=sys.stderr)
    if not args.json:
        for r in rows:
            print(
                f"{r['variant']:<24} {r['protocol']:<9} {r['view']:<10} {r['success_rate']:.2f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]"
                f" train {r['train_wall_s']} s"
            )
    print_result(
        {
            "encoder": args.encoder,
            "seed": args.seed,
            "trials_per_view": 3 * args.trials,
            **({"rows": rows} if args.json else {"variants": len(args.variants.split(","))}),
        },
        args.json,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
