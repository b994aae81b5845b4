"""Every bench runs, at a tiny size, as its user runs it (a fresh process, `--json`): a refactor that
breaks one fails here instead of going unseen until someone needs its figures. The figures
themselves are not checked (performance lives in the benches, not in timed tests), only that the
bench finishes and prints the keys its README row reads."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

BENCHES = {
    "ann": (["--n", "3000", "--queries", "20", "--spectrum", "powerlaw"], "rows"),
    "verify": (["--frames", "3000", "--datasets", "2"], "verify_full_mb_per_s"),
    "ingest": (["--episodes", "2", "--image-size", "32"], "ratio_flow_to_tfds"),
    "embed": (["--episodes", "1", "--image-size", "32", "--repeats", "1", "--datasets", "1"], "ratio_pipeline_to_forward"),
    "retrieval": (
        ["--sizes", "5000", "--datasets", "3", "--queries", "20", "--recall-queries", "5", "--sample-size", "200"],
        "filtered_index_p50_ms",
    ),
    "append": (["--sizes", "5000"], "ratio_large_to_small"),
    "serve": (["--frames", "5000", "--datasets", "3", "--queries", "30"], "vector_overhead_p50_ms_warm"),
    "cli": (["--episodes", "1", "--repeats", "1"], "noop_ingest_s"),
    "control": (["--encoder", "pixels", "--trials", "1", "--horizon", "1"], "rtcache_decisions_per_episode"),
    "disk": (["--write-gb", "0.07", "--probes", "2", "--gap-s", "0", "--bursts", "3"], "probes"),
    "sim_routing": (["--trials", "1"], None),
    "sim_key": (["--trials", "1", "--views", "wrist", "--protocols", "few-shot", "--weights", "1", "--keys", "image"], None),
    "sim_br": (["--trials", "1", "--views", "wrist", "--protocols", "few-shot", "--variants", "default,latent=2"], "rows"),
    "sim_fallback": (["--trials", "1", "--views", "wrist", "--thresholds", "-1"], "separation"),
}


def test_every_bench_has_a_smoke_run():
    assert set(BENCHES) == {p.stem for p in (REPO / "bench").glob("*.py") if not p.stem.startswith("_")}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BENCHES))
def test_bench_runs_at_a_tiny_size(name, tmp_path, prefect_harness):
    args, key = BENCHES[name]
    env = {**os.environ, "PREFECT_API_URL": prefect_harness, "TMPDIR": str(tmp_path)}  # a deep TMPDIR, as CI's may be
    done = subprocess.run(
        [sys.executable, str(REPO / "bench" / f"{name}.py"), *args, "--json"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    first = result[0] if isinstance(result, list) else result
    assert first and (key is None or key in first), sorted(first)
