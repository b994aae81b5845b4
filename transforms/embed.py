"""Batch embedding of lake frames with Beam's RunInference.

    frames files | ReadFrames (decode JPEG) | RunInference(KeyedModelHandler(EncoderModelHandler))
                 | ToEmbeddingRows | WriteLakePartitions | CollectStagedFiles

Frames that fail to decode reach the handler as `DecodeFailure` and come out as quarantine rows;
embedding proceeds for the rest. Placeholder frames (`dummy`) are skipped: frames = embedded +
quarantined + dummy. Each frames file gives its own embeddings file(s), named from the
encoder, its weights hash and the frames file, so incremental runs embed only new frames files."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Optional, Sequence

import apache_beam as beam
import numpy as np
from apache_beam.ml.inference.base import KeyedModelHandler, ModelHandler, PredictionResult, RunInference

from lake.files import FileEntry
from transforms.encoders import Encoder, EncoderInfo, load_encoder
from transforms.images import decode_rgb
from transforms.lakeio import TableRows, WriteLakePartitionsFn, run_to_staging
from transforms.tasks import FramesTask


@dataclass(frozen=True)
class FrameKey:
    dataset: str
    episode_id: str
    step_id: int
    camera: str
    frames_file: str

    @property
    def reference(self) -> str:
        return f"{self.episode_id}/{self.step_id}/{self.camera}"


@dataclass(frozen=True)
class DecodeFailure:
    reason: str


def _decode_record_batch(task: FramesTask, batch) -> list[tuple[FrameKey, Any]]:
    """One record batch of a frames file -> (key, decoded frame or DecodeFailure), in file order.
    Placeholder frames (dummy) are never embedded: they are not in the output."""
    columns = batch.to_pydict()
    out: list[tuple[FrameKey, Any]] = []
    for ds, episode_id, step_id, cam, jpeg, dummy in zip(
        columns["dataset"], columns["episode_id"], columns["step_id"], columns["camera"], columns["jpeg"], columns["dummy"]
    ):
        if dummy:
            continue
        key = FrameKey(ds, episode_id, int(step_id), cam, task.rel_path)
        try:
            value: Any = decode_rgb(jpeg)
        except Exception as exc:  # any decoder failure is the frame's problem, not the run's
            value = DecodeFailure(f"frame does not decode: {type(exc).__name__}: {exc}".splitlines()[0][:200])
        out.append((key, value))
    return out


class ReadFramesFn(beam.DoFn):
    """Stream a frames Parquet file in record batches and decode each JPEG (failures travel as
    values). Decoding reads one record batch ahead on a worker thread: the frames of batch i go
    through the forward pass (fused downstream, same thread) while batch i+1 decodes; the JPEG
    decoders and torch release the GIL. On 2 cores the gain is within noise; it is for machines with
    cores to spare. Only decoding runs on that thread: torch ops on a second thread slowed later
    forward passes.
    Order, and so the batches the model sees, are unchanged."""

    def __init__(self, batch_rows: int = 128, read_ahead: bool = True):
        self._batch_rows = batch_rows
        self._read_ahead = read_ahead
        self._pool = None

    def setup(self):
        from concurrent.futures import ThreadPoolExecutor

        if self._read_ahead:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rtcache-decode")

    def teardown(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def process(self, task: FramesTask):
        import pyarrow.parquet as pq

        cols = ["dataset", "episode_id", "step_id", "camera", "jpeg", "dummy"]
        batches = pq.ParquetFile(task.path).iter_batches(batch_size=self._batch_rows, columns=cols)
        if self._pool is None:
            for batch in batches:
                yield from _decode_record_batch(task, batch)
            return
        pending = None
        for batch in batches:
            ahead = self._pool.submit(_decode_record_batch, task, batch)
            if pending is not None:
                yield from pending.result()
            pending = ahead
        if pending is not None:
            yield from pending.result()


class EncoderModelHandler(ModelHandler[Any, Optional[np.ndarray], Encoder]):
    """RunInference handler: loads the encoder once per worker, embeds batches of decoded frames."""

    def __init__(self, info: EncoderInfo, device: str = "auto", min_batch_size: int = 8, max_batch_size: int = 64):
        super().__init__(min_batch_size=min_batch_size, max_batch_size=max_batch_size)
        self._info = info
        self._device = device

    def load_model(self) -> Encoder:
        return load_encoder(self._info, self._device)

    def run_inference(
        self, batch: Sequence[Any], model: Encoder, inference_args: Optional[dict] = None
    ) -> Iterable[PredictionResult]:
        good = [i for i, x in enumerate(batch) if isinstance(x, np.ndarray)]
        vectors = model.embed([batch[i] for i in good])
        out: list[Optional[np.ndarray]] = [None] * len(batch)
        for i, vector in zip(good, vectors):
            out[i] = vector
        return [PredictionResult(x, vector) for x, vector in zip(batch, out)]

    def get_num_bytes(self, batch: Sequence[Any]) -> int:
        return sum(x.nbytes for x in batch if isinstance(x, np.ndarray))

    def get_metrics_namespace(self) -> str:
        return "rtcache_embed"


class ToEmbeddingRowsFn(beam.DoFn):
    """(key, prediction) -> an embeddings row (float16) or a quarantine row with the reason."""

    def __init__(self, info: EncoderInfo):
        self._encoder = info.name
        self._group = f"{info.name}|{info.weights_hash}"

    def process(self, item):
        key, result = item
        group = f"{self._group}|{key.frames_file}"
        # camera first: each camera's rows are contiguous in the file, so its ANN segment reads
        # them in place (lake/vectors.py) instead of keeping a copy
        sort_key = f"{key.camera}|{key.episode_id}|{key.step_id:08d}"
        if result.inference is None:
            reason = result.example.reason if isinstance(result.example, DecodeFailure) else "no embedding produced"
            yield TableRows(
                "quarantine",
                key.dataset,
                group,
                sort_key,
                {
                    "dataset": [key.dataset],
                    "source": [f"embed:{self._encoder}:{key.frames_file}"],
                    "reference": [key.reference],
                    "reason": [reason],
                },
            )
            return
        yield TableRows(
            "embeddings",
            key.dataset,
            group,
            sort_key,
            {
                "dataset": [key.dataset],
                "episode_id": [key.episode_id],
                "step_id": [key.step_id],
                "camera": [key.camera],
                "encoder": [self._encoder],
                "vector": [np.asarray(result.inference, dtype=np.float16)],
            },
        )


class EmbedFrames(beam.PTransform):
    """Composite: frames-file tasks -> staged embeddings (and quarantine) files."""

    def __init__(
        self,
        info: EncoderInfo,
        lake: str,
        staging_subdir: str,
        device: str = "auto",
        min_batch_size: int = 8,
        max_batch_size: int = 64,
    ):
        super().__init__()
        self._info = info
        self._lake = lake
        self._subdir = staging_subdir
        self._handler = KeyedModelHandler(EncoderModelHandler(info, device, min_batch_size, max_batch_size))

    def expand(self, tasks):
        return (
            tasks
            | "ReadFrames" >> beam.ParDo(ReadFramesFn())
            | "Embed" >> RunInference(self._handler)
            | "ToEmbeddingRows" >> beam.ParDo(ToEmbeddingRowsFn(self._info))
            | "WriteLakePartitions" >> beam.ParDo(WriteLakePartitionsFn(self._lake, self._subdir))
        )


def run_embed_pipeline(
    tasks: Sequence[FramesTask],
    info: EncoderInfo,
    lake: str,
    staging_subdir: str,
    device: str = "auto",
    batch_size: int = 64,
    pipeline_args: Sequence[str] = (),
    pipeline: Optional[beam.Pipeline] = None,
    min_batch_size: Optional[int] = None,
) -> list[FileEntry]:
    """Embed the frames of `tasks`; returns the staged files written. Batches are `batch_size` frames
    (RunInference's BatchElements would otherwise start at the minimum and grow, and small batches
    waste a CPU forward pass); pass a smaller `min_batch_size` to let it adapt."""
    transform = EmbedFrames(info, lake, staging_subdir, device, min_batch_size or batch_size, batch_size)
    return run_to_staging(lake, staging_subdir, "EmbedFrames", tasks, transform, pipeline_args, pipeline)
