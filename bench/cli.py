"""What a user waits for: each command's wall time in a fresh process, and its ratio to the floor of
the libraries it stands on, measured in one run.

    .venv/bin/python bench/cli.py [--episodes 4] [--repeats 3] [--json]

Commands (each a fresh `rtcache` process; the local Prefect server up unless said otherwise). Each
pipeline command is timed twice: through the warm runner (flows/runner.py: the default) and in-process
(`RTCACHE_RUNNER=off`, every library imported by the command itself):

| command | floor (a fresh Python process doing only the library work) |
|---|---|
| query "SELECT dataset, count(*) FROM steps GROUP BY ALL" | import duckdb, the same SELECT over read_parquet of the version's files |
| versions | import json, read every manifest |
| search --image (tiny dinov2-siglip, hierarchical) | load the same two models with transformers, embed the image, one numpy dot per sampled block |
| ingest, no-op (inputs unchanged) | tfds: read the source's episodes (images left encoded) |
| ingest of one episode (a new dataset) | tfds: read that episode |
| append of one episode | tfds: read that episode |
| first command after a fresh PREFECT_HOME (ingest of one episode) | tfds: read that episode |

Also printed: the no-op ingest against our own planning code without Prefect (checksums, manifest
read): the orchestration overhead of a pipeline command, Prefect's import included. Medians of
`--repeats` runs; the first command after a fresh PREFECT_HOME runs once."""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
PY = sys.executable

from bench._report import print_result  # noqa: E402


def wall(cmd: list[str], env: dict, repeats: int = 1) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True)
        times.append(time.perf_counter() - t)
        if out.returncode != 0:
            raise SystemExit(f"bench/cli.py: {' '.join(cmd[:4])} ... failed: {out.stderr.strip()[-400:]}")
    return statistics.median(times)


def py(code: str) -> list[str]:
    return [PY, "-c", code]


def rtcache(*args: str) -> list[str]:
    return [PY, "-m", "flows.cli", *args]


FLOOR_QUERY = """
import duckdb, json, sys
v = json.load(open(sys.argv[1]))
files = [sys.argv[2] + '/' + e['path'] for e in v['tables']['steps']]
duckdb.sql(f"SELECT dataset, count(*) FROM read_parquet({files!r}) GROUP BY ALL").fetchall()
"""

FLOOR_VERSIONS = """
import glob, json, sys
[json.load(open(p)) for p in sorted(glob.glob(sys.argv[1] + '/*.json'))]
"""

FLOOR_TFDS = """
import os, sys
os.environ['TF_CPP_MIN_LOG_LEVEL'] = '3'
import tensorflow_datasets as tfds
b = tfds.builder_from_directory(sys.argv[1])
obs = b.info.features['steps']['observation']
skip = {'steps': {'observation': {k: tfds.decode.SkipDecoding() for k, f in obs.items() if isinstance(f, tfds.features.Image)}}}
n = int(sys.argv[2]) if len(sys.argv) > 2 else None
for i, ep in enumerate(tfds.as_numpy(b.as_dataset(split='train', decoders=skip))):
    list(ep['steps'])
    if n and i + 1 >= n:
        break
"""

FLOOR_SEARCH = """
import sys, glob
import numpy as np, torch, transformers
from PIL import Image
models, image, npys = sys.argv[1], sys.argv[2], sys.argv[3:]
img = np.asarray(Image.open(image).convert('RGB'))
parts = [(transformers.Dinov2Model, models + '/dinov2-large'), (transformers.SiglipVisionModel, models + '/siglip-so400m-patch14-384')]
x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float() / 255
x = torch.nn.functional.interpolate(x, size=(56, 56), mode='bilinear')
with torch.inference_mode():
    e = torch.cat([cls.from_pretrained(d).eval()(pixel_values=x).pooler_output for cls, d in parts], dim=1).numpy()[0]
e /= np.linalg.norm(e)
for p in npys:
    v = np.load(p, mmap_mode='r')
    np.argpartition(-(v.astype(np.float32) @ e), min(50, len(v) - 1))[:50]
"""

FLOOR_PLAN = """
import sys
from catalog.versions import current_version
from transforms.plan import plan_ingest
from transforms.registry import resolve_specs
plan_ingest([sys.argv[1]], resolve_specs())
current_version(sys.argv[2])
"""


def wait_for_runner(env: dict, timeout_s: float = 300.0) -> float:
    """Seconds until the warm runner (started when the first command exited) serves commands."""
    import json

    t = time.perf_counter()
    while time.perf_counter() - t < timeout_s:
        out = subprocess.run(rtcache("server", "status", "--json"), env=env, cwd=REPO, capture_output=True, text=True)
        st = json.loads(out.stdout or "{}").get("runner", {})
        if st.get("running") and st.get("fresh"):
            return time.perf_counter() - t
        time.sleep(1.0)
    raise SystemExit("bench/cli.py: the warm runner did not come up")


def both(cmd_for, env: dict, repeats: int) -> tuple[float, float]:
    """(warm runner, in-process) median wall of the command cmd_for(i) returns for run i."""
    cold_env = {**env, "RTCACHE_RUNNER": "off"}
    warm = statistics.median(wall(cmd_for(f"w{i}"), env) for i in range(repeats))
    cold = statistics.median(wall(cmd_for(f"c{i}"), cold_env) for i in range(repeats))
    return warm, cold


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="rtcache-bench-cli-"))
    home = work / "prefect-home"
    env = {**os.environ, "PREFECT_HOME": str(home), "TF_CPP_MIN_LOG_LEVEL": "3", "PYTHONPATH": str(REPO)}
    for k in ("PREFECT_API_URL", "RTCACHE_RUNNER"):
        env.pop(k, None)
    root, fx, one, models = work / "root", work / "fx", work / "one", work / "models"
    out: dict = {}
    r = a.repeats
    try:
        subprocess.run(
            rtcache("fixtures", "--out", str(fx), "--datasets", "jaco_play,bridge", "--episodes", str(a.episodes)),
            env=env,
            cwd=REPO,
            check=True,
            capture_output=True,
        )
        subprocess.run(
            rtcache("fixtures", "--out", str(one), "--datasets", "taco_play", "--episodes", "1", "--seed", "7"),
            env=env,
            cwd=REPO,
            check=True,
            capture_output=True,
        )
        subprocess.run(rtcache("models", "init-tiny", "--out", str(models)), env=env, cwd=REPO, check=True, capture_output=True)
        src, lab, single = fx / "jaco_play" / "0.1.0", fx / "bridge" / "0.1.0", one / "taco_play" / "0.1.0"
        first = wall(rtcache("ingest", "--source", str(single), "--root", str(work / "first")), env)
        out["first_command_fresh_prefect_home_s"] = round(first, 3)
        out["runner_ready_after_s"] = round(wait_for_runner(env), 1)
        tfds_one = wall(py(FLOOR_TFDS) + [str(single), "1"], env, r)
        tfds_src = wall(py(FLOOR_TFDS) + [str(src)], env, r)
        out["floor_tfds_read_one_episode_s"] = round(tfds_one, 3)
        out["floor_tfds_read_source_s"] = round(tfds_src, 3)
        out["ratio_first_command_to_tfds"] = round(first / tfds_one, 2)
        build = [
            "build",
            "--source",
            str(src),
            "--encoder",
            "dinov2-siglip",
            "--model-dir",
            str(models),
            "--sample-size",
            "200",
            "--no-publish",
            "--root",
            str(root),
        ]
        subprocess.run(rtcache(*build), env=env, cwd=REPO, check=True, capture_output=True)
        warm, cold = both(lambda i: rtcache("ingest", "--source", str(src), "--root", str(root)), env, r)
        plan = wall(py(FLOOR_PLAN) + [str(src), str(root)], env, r)
        out.update(
            noop_ingest_s=round(warm, 3),
            noop_ingest_in_process_s=round(cold, 3),
            ratio_noop_ingest_to_tfds=round(warm / tfds_src, 2),
            planning_without_prefect_s=round(plan, 3),
            orchestration_overhead_s=round(warm - plan, 3),
            orchestration_overhead_in_process_s=round(cold - plan, 3),
        )
        warm, cold = both(lambda i: rtcache(*build), env, r)
        out.update(noop_build_s=round(warm, 3), noop_build_in_process_s=round(cold, 3))
        warm, cold = both(lambda i: rtcache("ingest", "--source", str(single), "--root", str(work / f"one-{i}")), env, r)
        out.update(
            ingest_one_episode_s=round(warm, 3),
            ingest_one_episode_in_process_s=round(cold, 3),
            ratio_ingest_one_to_tfds=round(warm / tfds_one, 2),
        )
        appended = {}

        def append_cmd(i):
            dst = work / f"append-{i}"
            if not dst.exists():  # each run appends onto its own copy of the built root
                import shutil

                shutil.copytree(root, dst)
            appended[i] = dst
            return rtcache("append", "--source", str(lab), "--model-dir", str(models), "--no-publish", "--root", str(dst))

        warm, cold = both(append_cmd, env, r)
        tfds_lab = wall(py(FLOOR_TFDS) + [str(lab)], env, r)
        out.update(append_s=round(warm, 3), append_in_process_s=round(cold, 3), ratio_append_to_tfds=round(warm / tfds_lab, 2))
        warm, cold = both(
            lambda i: rtcache(
                "append", "--source", str(lab), "--model-dir", str(models), "--no-publish", "--root", str(appended["w0"])
            ),
            env,
            r,
        )
        out.update(noop_append_s=round(warm, 3), noop_append_in_process_s=round(cold, 3))
        manifest = sorted((root / "lake" / "versions").glob("*.json"))[-1]
        q = wall(rtcache("query", "SELECT dataset, count(*) FROM steps GROUP BY ALL", "--root", str(root)), env, r)
        qf = wall(py(FLOOR_QUERY) + [str(manifest), str(root / "lake")], env, r)
        out.update(query_s=round(q, 3), floor_query_s=round(qf, 3), ratio_query_to_duckdb=round(q / qf, 2))
        v = wall(rtcache("versions", "--root", str(root)), env, r)
        vf = wall(py(FLOOR_VERSIONS) + [str(root / "lake" / "versions")], env, r)
        out.update(versions_s=round(v, 3), floor_versions_s=round(vf, 3), ratio_versions_to_json=round(v / vf, 2))
        image = work / "query.png"
        subprocess.run(
            py(
                "import sys, numpy as np; from PIL import Image; Image.fromarray((np.random.default_rng(0).random((64, 64, 3)) * 255).astype('uint8')).save(sys.argv[1])"
            )
            + [str(image)],
            env=env,
            check=True,
        )
        s = wall(
            rtcache("search", "--image", str(image), "--camera", "front", "--model-dir", str(models), "--root", str(root)), env, r
        )
        npys = [
            str(p) for p in (root / "lake" / "data" / "index_mmap").rglob("front-*.npy") if not p.name.endswith(".centres.npy")
        ]
        sf = wall(py(FLOOR_SEARCH) + [str(models), str(image), *npys], env, r)
        out.update(search_s=round(s, 3), floor_search_s=round(sf, 3), ratio_search_to_models=round(s / sf, 2))
        out["targets"] = {
            "orchestration_overhead_s": 2.0,
            "noop_ingest_s": 3.0,
            "noop_build_s": 3.0,
            "noop_append_s": 3.0,
            "query_s": 1.0,
            "ratio_query_to_duckdb": 3.0,
        }
    finally:
        subprocess.run(rtcache("server", "stop"), env=env, cwd=REPO, capture_output=True)
        if not os.environ.get("RTCACHE_BENCH_KEEP"):
            import shutil

            shutil.rmtree(work, ignore_errors=True)
    print_result(out, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
