"""`make demo`: the main job end to end on embedded defaults: fixtures -> tiny random encoders ->
`rtcache build` (ingest, embed, centroids and local indexes, publish to embedded Qdrant) -> `rtcache
append` of new lab episodes (twice: the second is a no-op) -> lineage, a diff, a few queries.

It drives the `rtcache` CLI itself, so the demo exercises exactly what users run."""

from __future__ import annotations

import argparse
import os
import shutil
import sys

from flows.cli import main as rtcache
from transforms.fixtures import LAYOUTS

QUERIES = (
    "SELECT dataset, status, episodes_in, episodes_ingested, episodes_quarantined, episodes_filtered, steps FROM datasets ORDER BY dataset",
    "SELECT dataset, count(*) AS steps, round(sum(t) / count(*), 2) AS mean_t, count(DISTINCT episode_id) AS episodes FROM steps GROUP BY dataset ORDER BY dataset",
    "SELECT camera, count(*) AS frames, min(height) AS min_h, max(width) AS max_w FROM frames GROUP BY camera ORDER BY frames DESC",
    "SELECT dataset, episode_id, step_id, round(action[1], 4) AS dx, round(action[7], 1) AS gripper FROM steps WHERE is_last ORDER BY dataset LIMIT 5",
    "SELECT encoder, count(*) AS frames, len(any_value(vector)) AS dim FROM embeddings GROUP BY encoder",
    "SELECT dataset, camera, frames, sampled, round(fraction, 3) AS fraction FROM local_index_stats WHERE camera IS NOT NULL ORDER BY dataset, camera LIMIT 8",
)


def _step(argv: list[str]) -> None:
    print(f"\n$ rtcache {' '.join(argv)}", flush=True)
    if rtcache(argv) != 0:
        raise SystemExit(1)


def run_demo(out: str, episodes: int = 4, seed: int = 0) -> int:
    fixtures = os.path.join(out, "fixtures")
    root = os.path.join(out, "root")
    shutil.rmtree(root, ignore_errors=True)
    if not os.path.isdir(fixtures):  # fixtures are deterministic by seed: reuse them when present
        _step(["fixtures", "--out", fixtures, "--episodes", str(episodes), "--seed", str(seed)])
    names = sorted(n for n in os.listdir(fixtures) if n in LAYOUTS)
    sources = [x for name in names for x in ("--source", os.path.join(fixtures, name))]
    models = os.path.join(out, "models")
    if not os.path.isdir(models):
        _step(["models", "init-tiny", "--out", models])
    _step(["build", *sources, "--encoder", "dinov2-siglip", "--model-dir", models, "--sample-size", "50", "--root", root])
    lab = os.path.join(out, "lab")
    if not os.path.isdir(lab):
        from transforms.fixtures import write_fixture

        write_fixture(lab, "bridge", episodes=2, seed=seed + 100)
    lab_source = os.path.join(lab, "bridge", "0.1.0")
    _step(["append", "--source", lab_source, "--model-dir", models, "--root", root])
    _step(["append", "--source", lab_source, "--model-dir", models, "--root", root])
    _step(["versions", "--root", root])
    _step(["versions", "--root", root, "--diff", "v3", "v4"])
    for sql in QUERIES:
        _step(["query", sql, "--root", root])
    print(f'\nDemo lake at {root}. Try: .venv/bin/rtcache query "SELECT * FROM datasets" --root {root}')
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="demo-data")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    return run_demo(args.out, args.episodes, args.seed)


if __name__ == "__main__":
    sys.exit(main())
