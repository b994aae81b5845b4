"""Ingest throughput: `rtcache ingest` against tfds alone iterating the same steps (images not decoded).

    .venv/bin/python bench/ingest.py [--episodes 100] [--image-size 128] [--json]

Prints steps/s and the wall-time ratio ingest / tfds, measured in one run. Two ingest figures:
the whole CLI command (a fresh process: imports, Prefect's temporary server, Beam, commit) and the
ingest flow inside a warm process (what a scheduled Prefect deployment pays)."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import print_result  # noqa: E402

DATASETS = (
    "fractal20220817_data",
    "bridge",
    "taco_play",
    "jaco_play",
    "stanford_hydra_dataset_converted_externally_to_rlds",
    "austin_buds_dataset_converted_externally_to_rlds",
    "berkeley_cable_routing",
    "furniture_bench_dataset_converted_externally_to_rlds",
)


def tfds_iterate(dirs: list[Path]) -> tuple[float, int]:
    """tfds alone: iterate every step of every episode, image decoding skipped."""
    import tensorflow_datasets as tfds

    t0 = time.perf_counter()
    steps = 0
    for d in dirs:
        b = tfds.builder_from_directory(str(d))
        obs = b.info.features["steps"]["observation"]
        skip = {k: tfds.decode.SkipDecoding() for k, f in obs.items() if isinstance(f, tfds.features.Image)}
        ds = b.as_dataset(split="train", decoders={"steps": {"observation": skip}})
        for episode in tfds.as_numpy(ds):
            for _ in episode["steps"]:
                steps += 1
    return time.perf_counter() - t0, steps


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--image-size", default="128")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    from transforms.fixtures import write_fixtures

    work = Path(tempfile.mkdtemp(prefix="rtcache-bench-ingest-"))
    size = None if a.image_size == "real" else int(a.image_size)
    dirs = write_fixtures(work / "src", DATASETS, episodes=a.episodes, seed=a.seed, image_size=size)
    tfds_iterate(dirs[:1])  # warm imports and the page cache for both sides alike
    tfds_s, src_steps = tfds_iterate(dirs)

    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    cmd = [sys.executable, "-m", "flows.cli", "ingest", "--root", str(work / "cli-root"), "--json"]
    for d in dirs:
        cmd += ["--source", str(d)]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    cli_s = time.perf_counter() - t0
    if out.returncode != 0:
        print(out.stderr, file=sys.stderr)
        return 1
    report = json.loads(out.stdout)
    unified = sum(d["steps"] for d in report["datasets"].values())

    from flows.ingest import ingest_flow

    ingest_flow(sources=[str(dirs[0])], root=str(work / "warm"))  # warm the flow machinery
    t0 = time.perf_counter()
    ingest_flow(sources=[str(d) for d in dirs], root=str(work / "flow-root"))
    flow_s = time.perf_counter() - t0

    result = {
        "datasets": len(dirs),
        "episodes": a.episodes * len(dirs),
        "source_steps": src_steps,
        "unified_steps": unified,
        "image_size": a.image_size,
        "tfds_iterate_s": round(tfds_s, 3),
        "cli_ingest_s": round(cli_s, 3),
        "flow_ingest_s": round(flow_s, 3),
        "cli_source_steps_per_s": round(src_steps / cli_s, 1),
        "flow_source_steps_per_s": round(src_steps / flow_s, 1),
        "ratio_cli_to_tfds": round(cli_s / tfds_s, 3),
        "ratio_flow_to_tfds": round(flow_s / tfds_s, 3),
        "target_ratio": 1.5,
    }
    print_result(result, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
