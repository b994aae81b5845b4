"""Embedding throughput: the whole embed pipeline against the bare model forward pass.

    .venv/bin/python bench/embed.py [--episodes 16] [--image-size 128] [--batch-size 64] [--model-dir DIR] [--full-size] [--json]

Both sides run on the same device over the same frames in the same batches, in one run; they
alternate --repeats times and the best run of each is kept (these machines are noisy); the median
of the per-repeat ratios is printed beside it. The pipeline figure covers reading frames from the
lake, JPEG decode, batched preprocessing, the forward pass, float16 conversion and writing Parquet
(Beam's in-process runner, RunInference). The bare
figure is the model forward alone on already-preprocessed batches. Without --model-dir the tiny
random models of `rtcache models init-tiny` are used (real widths 1024 + 1152, one layer, 56 px)."""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import print_result  # noqa: E402

DATASETS = ("jaco_play", "taco_play", "austin_buds_dataset_converted_externally_to_rlds", "fractal20220817_data")


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--encoder", default="dinov2-siglip")
    p.add_argument("--model-dir", default=None)
    p.add_argument("--device", default="auto")
    p.add_argument("--repeats", type=int, default=4, help="alternating runs of each side; the best of each is kept")
    p.add_argument(
        "--full-size",
        action="store_true",
        help="randomly initialised models of the real architectures (ViT-L/14 at 224 px, so400m at 384 px): "
        "real compute, meaningless vectors; use few --episodes, CPU forward is seconds a frame",
    )
    p.add_argument("--datasets", type=int, default=len(DATASETS), help="how many of the fixture datasets to use")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)

    from flows.cli import _quiet_environment

    _quiet_environment(False, orchestrated=True)
    import pyarrow.parquet as pq

    from catalog.versions import current_version
    from lake.files import lake_dir
    from transforms.embed import FramesTask, load_encoder, run_embed_pipeline
    from transforms.encoders import resolve_encoder, write_tiny_models
    from transforms.fixtures import write_fixtures
    from transforms.images import decode_rgb

    work = Path(tempfile.mkdtemp(prefix="rtcache-bench-embed-"))
    model_dir = a.model_dir or str(work / "models")
    if a.full_size and not a.model_dir:
        from transforms.encoders import write_full_size_random_models

        write_full_size_random_models(model_dir)
    elif not a.model_dir:
        write_tiny_models(model_dir)
    dirs = write_fixtures(work / "src", DATASETS[: a.datasets], episodes=a.episodes, seed=0, image_size=a.image_size)
    root = work / "root"
    # ingest in a child process: a Prefect flow run in this process would leave its temporary API
    # server (a uvicorn subprocess, a few % of a core) running through both measurements
    ingest = [sys.executable, "-m", "flows.cli", "ingest", "--root", str(root)] + [f"--source={d}" for d in dirs]
    subprocess.run(ingest, check=True, stdout=subprocess.DEVNULL)
    v = current_version(root)
    tasks = [FramesTask(e.dataset, str(lake_dir(root) / e.path), e.path) for e in v.files("frames")]
    info = resolve_encoder(a.encoder, model_dir)

    # bare forward pass: the same loaded model the pipeline runs, the same frames preprocessed ahead
    # of time, in the same batch size
    enc = load_encoder(info, a.device)
    frames = [decode_rgb(j) for t in tasks for j in pq.read_table(t.path, columns=["jpeg"])["jpeg"].to_pylist()]
    batches = [frames[i : i + a.batch_size] for i in range(0, len(frames), a.batch_size)]
    pre = [[part.prepare(b) for part in enc._parts] for b in batches]
    # the pipeline's fixed cost (graph construction, runner start, staging manifest): one frame
    one = work / "one-frame.parquet"
    pq.write_table(pq.read_table(tasks[0].path).slice(0, 1), one)
    one_task = [FramesTask(tasks[0].dataset, str(one), tasks[0].rel_path)]
    enc.forward_preprocessed(pre[0])  # warm-up
    run_embed_pipeline(one_task, info, str(lake_dir(root)), "bench/warm", a.device, a.batch_size)  # warm-up

    def bare() -> float:
        t0 = time.perf_counter()
        for x in pre:
            enc.forward_preprocessed(x)
        if enc.device.startswith("cuda"):
            import torch

            torch.cuda.synchronize()
        return time.perf_counter() - t0

    def pipeline(rep: int) -> float:
        t0 = time.perf_counter()
        files = run_embed_pipeline(tasks, info, str(lake_dir(root)), f"bench/run{rep}", a.device, a.batch_size)
        elapsed = time.perf_counter() - t0
        assert sum(f.rows for f in files if f.table == "embeddings") == len(frames)
        return elapsed

    def fixed(rep: int) -> float:
        t0 = time.perf_counter()
        run_embed_pipeline(one_task, info, str(lake_dir(root)), f"bench/one{rep}", a.device, a.batch_size)
        return time.perf_counter() - t0

    # alternate the two, a.repeats times each, and keep each one's best (the least disturbed) run
    forward_runs, pipeline_runs, fixed_runs = [], [], []
    for rep in range(a.repeats):
        forward_runs.append(bare())
        pipeline_runs.append(pipeline(rep))
        fixed_runs.append(fixed(rep))
    forward_s, pipeline_s = min(forward_runs), min(pipeline_runs)

    result = {
        "encoder": info.name,
        "dim": info.dim,
        "tiny_random_weights": info.tiny,
        "full_size_random_weights": a.full_size,
        "device": enc.device,
        "frames": len(frames),
        "batch_size": a.batch_size,
        "image_size": a.image_size,
        "repeats": a.repeats,
        "pipeline_runs_s": [round(x, 3) for x in pipeline_runs],
        "forward_runs_s": [round(x, 3) for x in forward_runs],
        "pipeline_s": round(pipeline_s, 3),
        "forward_s": round(forward_s, 3),
        "pipeline_frames_per_s": round(len(frames) / pipeline_s, 1),
        "forward_frames_per_s": round(len(frames) / forward_s, 1),
        "pipeline_fixed_s": round(min(fixed_runs), 3),
        "ratio_pipeline_to_forward": round(pipeline_s / forward_s, 3),
        "target_ratio": 1.3,
        # each repeat's pipeline over the forward measured just before it, median: less sensitive
        # to one side's best run landing in a quieter moment of a noisy machine than the other's
        "ratio_paired_median": round(statistics.median(p / f for p, f in zip(pipeline_runs, forward_runs)), 3),
    }
    print_result(result, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
