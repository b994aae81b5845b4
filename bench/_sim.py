"""What every simulated-evaluation bench shares: its common options (memory, encoder, seed, trials,
horizon, views, --json) and the evaluation's memory, prepared once under --root (or a fresh folder)
by `prepare_memory`, exactly as `rtcache eval` prepares it."""

from __future__ import annotations

import argparse
import tempfile


def sim_parser(doc: str, protocols: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", default=None)
    parser.add_argument("--encoder", default="pixels")
    parser.add_argument("--model-dir", default=None)
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--trials", type=int, default=4, help="trials per view and object")
    parser.add_argument("--horizon", type=int, default=3)
    parser.add_argument("--protocols", default=protocols)
    parser.add_argument("--views", default="wrist,side,front")
    parser.add_argument("--json", action="store_true")
    return parser


def prepared_memory(args, prefix: str) -> tuple[str, object]:
    """(root, model dir) of the evaluation's memory, built unless --root already holds it."""
    from prefect.testing.utilities import prefect_test_harness

    from flows.evaluation.memory import eval_model_dir, prepare_memory

    root = args.root or tempfile.mkdtemp(prefix=prefix)
    model_dir = eval_model_dir(root, args.encoder, args.model_dir)
    with prefect_test_harness(server_startup_timeout=120):
        prepare_memory(root, args.encoder, model_dir)
    return root, model_dir
