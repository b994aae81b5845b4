"""Arrow schemas of the trajectory lake. The schema is the contract: bump LAKE_SCHEMA_VERSION on any
change, since it feeds every dataset version's content hash and is checked when a lake is read."""

from __future__ import annotations

import pyarrow as pa

LAKE_SCHEMA_VERSION = "3"  # 2: episodes.split, steps.state, frames.dummy, the duplicates table; 3: one frame per source frame
TARGET_HZ = 10.0
ACTION_DIM = 7  # [dx, dy, dz, droll, dpitch, dyaw, gripper]; metres, radians, gripper 1=open 0=closed
STATE_DIM = 3  # end-effector position (x, y, z), in the dataset's own frame and units

EPISODES = pa.schema(
    [
        ("dataset", pa.string()),
        ("episode_id", pa.string()),
        ("n_steps", pa.int32()),
        ("source_n_steps", pa.int32()),
        ("source_hz", pa.float32()),
        ("language_instruction", pa.string()),
        ("source", pa.string()),
        ("split", pa.string()),  # the tfds split the record was read from
        ("source_shard", pa.string()),
        ("record_index", pa.int64()),
        ("record_sha1", pa.string()),  # sha1 of the serialized record: the episode's content identity
    ]
)

STEPS = pa.schema(
    [
        ("dataset", pa.string()),
        ("episode_id", pa.string()),
        ("step_id", pa.int32()),
        ("t", pa.float64()),
        ("action", pa.list_(pa.float32(), ACTION_DIM)),
        ("is_first", pa.bool_()),
        ("is_last", pa.bool_()),
        ("is_terminal", pa.bool_()),
        ("language_instruction", pa.string()),
        # proprioceptive state (end-effector position, the dataset's own frame: STATE_DIM values) of
        # the source step whose frame the step stores; null when the dataset's spec names no `state`
        # (a variable-size list: Parquet cannot round-trip a null fixed-size list)
        ("state", pa.list_(pa.float32())),
        # the step whose frames rows hold this step's images: the first unified step that shows the
        # same source frame (a 3 Hz source resampled to 10 Hz shows each frame on ~3.3 steps; it is
        # stored, embedded and indexed once, under its first step)
        ("frame_step", pa.int32()),
    ]
)

# One row per source frame and camera, keyed by the first unified step that shows it (step_id); the
# steps that show it too name it by `steps.frame_step`.
FRAMES = pa.schema(
    [
        ("dataset", pa.string()),
        ("episode_id", pa.string()),
        ("step_id", pa.int32()),
        ("camera", pa.string()),
        ("jpeg", pa.binary()),
        ("height", pa.int32()),
        ("width", pa.int32()),
        # a placeholder the source stored for a missing image (RLDS fills a constant frame and may
        # flag it, e.g. episode_metadata/has_image_k): kept, counted, never embedded or searched
        ("dummy", pa.bool_()),
        # the source step the image was recorded at: (dataset, episode_id, camera, source_step) is
        # unique too (each source frame stored once)
        ("source_step", pa.int32()),
    ]
)

QUARANTINE = pa.schema(
    [
        ("dataset", pa.string()),
        ("source", pa.string()),
        ("reference", pa.string()),
        ("reason", pa.string()),
    ]
)

# Episodes whose content (the serialized record) was already read: another split, shard or folder
# holding the same record, or an append of episodes the dataset already has. They land once;
# `duplicate_of` is the episode id of the copy that landed.
DUPLICATES = pa.schema(
    [
        ("dataset", pa.string()),
        ("source", pa.string()),
        ("split", pa.string()),
        ("reference", pa.string()),
        ("duplicate_of", pa.string()),
    ]
)

# Embeddings are stored as float16: half the bytes of float32 (the paper's ~95 GB becomes ~48 GB)
# and retrieval is exact over these stored values (float16 -> float32 is lossless). Encoders differ in
# width, so the vector is a list whose length is the encoder's dimension.
VECTOR16 = pa.list_(pa.float16())

EMBEDDINGS = pa.schema(
    [
        ("dataset", pa.string()),
        ("episode_id", pa.string()),
        ("step_id", pa.int32()),
        ("camera", pa.string()),
        ("encoder", pa.string()),
        ("vector", VECTOR16),
    ]
)

# Paper eq. 2: the mean embedding per dataset (camera null) and per (dataset, camera), with its count,
# in float64 so that appends update it exactly by a running mean.
CENTROIDS = pa.schema(
    [
        ("dataset", pa.string()),
        ("camera", pa.string()),
        ("encoder", pa.string()),
        ("count", pa.int64()),
        ("vector", pa.list_(pa.float64())),
    ]
)

# Paper Stage 2: a seeded sample of each dataset's (and each camera's; camera null = all cameras)
# embeddings. `priority` is the seeded hash that orders the uniform sample (bottom-k sampling).
LOCAL_INDEX = pa.schema(
    [
        ("dataset", pa.string()),
        ("camera", pa.string()),
        ("encoder", pa.string()),
        ("episode_id", pa.string()),
        ("step_id", pa.int32()),
        ("priority", pa.float64()),
        ("vector", VECTOR16),
    ]
)

# Tables stored as Parquet, partitioned by dataset, in every lake version.
LAKE_TABLES: dict[str, pa.Schema] = {
    "episodes": EPISODES,
    "steps": STEPS,
    "frames": FRAMES,
    "quarantine": QUARANTINE,
    "duplicates": DUPLICATES,
    "embeddings": EMBEDDINGS,
    "centroids": CENTROIDS,
    "local_index": LOCAL_INDEX,
}

# The `datasets` view is built from the version manifest, not from Parquet.
DATASETS = pa.schema(
    [
        ("dataset", pa.string()),
        ("hz", pa.float64()),
        ("kind", pa.string()),
        ("status", pa.string()),  # "ingested" or "filtered"
        ("reason", pa.string()),
        ("source", pa.string()),
        ("episodes_in", pa.int64()),
        ("episodes_ingested", pa.int64()),
        ("episodes_quarantined", pa.int64()),
        ("episodes_filtered", pa.int64()),
        ("episodes_duplicate", pa.int64()),
        ("steps", pa.int64()),
        ("frames", pa.int64()),
        ("frames_dummy", pa.int64()),
    ]
)
