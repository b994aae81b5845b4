"""Reading tfds RLDS builder directories: source resolution, TFRecord records with CRC checks, and
episode decoding with the builder's own features (numpy path, no tf.data)."""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence

import numpy as np

from schemas.errors import EpisodeError, SourceError

_MASK_DELTA = 0xA282EAD8


@dataclass(frozen=True)
class Shard:
    """One TFRecord file of a split, with the record count dataset_info.json promises."""

    path: str
    split: str
    index: int
    expected_records: int
    size: int
    sha256: str

    @property
    def name(self) -> str:
        return Path(self.path).name


@dataclass(frozen=True)
class Source:
    """A resolved tfds builder directory."""

    path: str
    name: str
    version: str
    shards: tuple[Shard, ...]
    splits: tuple[str, ...] = ()  # the splits read, in dataset_info.json's order

    @property
    def expected_episodes(self) -> int:
        return sum(s.expected_records for s in self.shards)


class ShardCorruptionError(Exception):
    """A shard could not be read past record `index` (bad CRC or truncation)."""

    def __init__(self, index: int, offset: int, reason: str):
        super().__init__(f"{reason} at record {index} (byte {offset})")
        self.index = index
        self.offset = offset
        self.reason = reason


def _masked_crc(data: bytes) -> int:
    import google_crc32c

    crc = google_crc32c.value(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def read_tfrecords(path: str) -> Iterator[tuple[int, bytes]]:
    """Yield (index, payload) for each record, verifying both CRCs; raise ShardCorruptionError on the
    first bad or truncated record so that the records before it are kept."""
    with open(path, "rb") as handle:
        index = 0
        offset = 0
        while True:
            header = handle.read(12)
            if not header:
                return
            if len(header) < 12:
                raise ShardCorruptionError(index, offset, "truncated record header")
            (length,) = struct.unpack("<Q", header[:8])
            (length_crc,) = struct.unpack("<I", header[8:])
            if _masked_crc(header[:8]) != length_crc:
                raise ShardCorruptionError(index, offset, "bad length CRC")
            payload = handle.read(length)
            footer = handle.read(4)
            if len(payload) < length or len(footer) < 4:
                raise ShardCorruptionError(index, offset, "truncated record")
            if _masked_crc(payload) != struct.unpack("<I", footer)[0]:
                raise ShardCorruptionError(index, offset, "bad data CRC")
            yield index, payload
            index += 1
            offset += 16 + length


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 22), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _builder_dir(path: Path) -> Path:
    """Accept a builder version dir, or a dataset dir holding version dirs (the newest is taken)."""
    if (path / "dataset_info.json").is_file():
        return path
    versions = (
        sorted(
            (p for p in path.iterdir() if p.is_dir() and (p / "dataset_info.json").is_file()),
            key=lambda p: tuple(int(x) if x.isdigit() else 0 for x in p.name.split(".")),
        )
        if path.is_dir()
        else []
    )
    if versions:
        return versions[-1]
    raise SourceError(str(path), "not a tfds builder directory (no dataset_info.json)")


@dataclass(frozen=True)
class SplitInfo:
    """One split of dataset_info.json: its name, the record count of each shard, the file template."""

    name: str
    shard_lengths: tuple[int, ...]
    template: str


def _read_info(builder: Path) -> tuple[str, str, list[SplitInfo], str]:
    """(dataset name, file format, splits, version) from dataset_info.json; a malformed file is one
    error naming it."""
    info_path = builder / "dataset_info.json"
    try:
        info = json.loads(info_path.read_text())
        name = info.get("name")
        file_format = info.get("fileFormat", "tfrecord")
        splits = [
            SplitInfo(
                str(sp["name"]),
                tuple(int(x) for x in sp.get("shardLengths", [])),
                str(sp.get("filepathTemplate", "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}")),
            )
            for sp in info.get("splits", [])
        ]
        version = str(info.get("version", builder.name))
    except (OSError, ValueError) as exc:
        raise SourceError(str(info_path), f"unreadable dataset_info.json: {exc}") from None
    except (KeyError, TypeError, AttributeError) as exc:
        raise SourceError(str(info_path), f"malformed dataset_info.json: {type(exc).__name__}: {exc}") from None
    if not name or not isinstance(name, str):
        raise SourceError(str(info_path), "dataset_info.json has no dataset name")
    if file_format != "tfrecord":
        raise SourceError(str(builder), f"unsupported file format {file_format!r} (only tfrecord)")
    return name, file_format, splits, version


def _split_shards(builder: Path, name: str, file_format: str, split: SplitInfo) -> list[Shard]:
    n = len(split.shard_lengths)
    shards = []
    for i, expected in enumerate(split.shard_lengths):
        fname = (
            split.template.replace("{DATASET}", name)
            .replace("{SPLIT}", split.name)
            .replace("{FILEFORMAT}", file_format)
            .replace("{SHARD_X_OF_Y}", f"{i:05d}-of-{n:05d}")
            .replace("{SHARD_INDEX}", f"{i:05d}")
            .replace("{NUM_SHARDS}", f"{n:05d}")
        )
        fpath = builder / fname
        if fpath.resolve().parent != builder.resolve():
            raise SourceError(str(builder / "dataset_info.json"), f"shard name {fname!r} points outside the builder directory")
        if not fpath.is_file():
            raise SourceError(str(fpath), "shard listed in dataset_info.json is missing")
        shards.append(Shard(str(fpath), split.name, i, expected, fpath.stat().st_size, _sha256(fpath)))
    return shards


def builder_dirs(path: str | Path) -> list[Path]:
    """The builder directories a --source names, cheaply (no shard is read): itself or its newest
    version, or each dataset folder of a folder of datasets (as `rtcache fixtures` writes them);
    else a SourceError naming the path and what it holds."""
    folder = Path(path).expanduser()
    if not folder.exists():
        raise SourceError(str(folder), "source directory does not exist")
    try:
        return [_builder_dir(folder)]
    except SourceError:
        pass
    inner = []
    for child in sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []:
        try:
            inner.append(_builder_dir(child))
        except SourceError:
            continue
    if not inner:
        raise SourceError(str(folder), "not a tfds builder directory (no dataset_info.json here or in a version folder below)")
    return inner


def check_source(builder: Path) -> str:
    """The dataset name of a builder directory, after the checks that need no shard read
    (features.json present, dataset_info.json readable): what the CLI checks before any server."""
    if not (builder / "features.json").is_file():
        raise SourceError(str(builder), "not a tfds builder directory (no features.json)")
    return _read_info(builder)[0]


def resolve_source(path: str | Path, splits: Optional[Sequence[str]] = None) -> Source:
    """Check that `path` is a readable tfds builder dir and list its shards with checksums: every
    split by default, else the named ones (an unknown split name is an error naming the path)."""
    builder = Path(path).expanduser()
    if not builder.exists():
        raise SourceError(str(builder), "source directory does not exist")
    builder = _builder_dir(builder)
    if not (builder / "features.json").is_file():
        raise SourceError(str(builder), "not a tfds builder directory (no features.json)")
    name, file_format, all_splits, version = _read_info(builder)
    available = [sp.name for sp in all_splits]
    unknown = [sp for sp in (splits or ()) if sp not in available]
    if unknown:
        raise SourceError(str(builder), f"no split {unknown[0]!r} (has: {', '.join(available) or 'none'})")
    chosen = [sp for sp in all_splits if not splits or sp.name in splits]
    shards = [shard for sp in chosen for shard in _split_shards(builder, name, file_format, sp)]
    if not shards:
        raise SourceError(str(builder), "dataset_info.json lists no shards")
    return Source(str(builder), name, version, tuple(shards), tuple(sp.name for sp in chosen))


def record_identifiers(raw: bytes, keys: tuple[str, ...]) -> Optional[str]:
    """The source's own identifiers of a serialized episode (its top-level `keys`, those present),
    read from the tf.train.Example without decoding the steps; None when it has none or does not
    parse (the unify pass then quarantines it with the reason)."""
    from tensorflow.core.example import example_pb2

    from transforms.identity import compose_identifiers

    try:
        feature = example_pb2.Example.FromString(raw).features.feature
    except Exception:
        return None
    values = []
    for key in keys:
        if key not in feature:
            continue
        field = feature[key]
        kind = field.WhichOneof("kind")
        if kind == "bytes_list":
            values.append(b"/".join(field.bytes_list.value))
        elif kind == "int64_list":
            values.append("/".join(str(int(v)) for v in field.int64_list.value))
    return compose_identifiers(values)


def load_features(builder_dir: str):
    """The builder's own feature connector, from its features.json."""
    import tensorflow_datasets as tfds

    try:
        return tfds.features.FeatureConnector.from_config(builder_dir)
    except Exception as exc:
        raise SourceError(str(Path(builder_dir) / "features.json"), f"cannot load features: {exc}".splitlines()[0]) from None


def skip_image_decoders(features) -> dict[str, Any]:
    """Decoders that leave every Image feature as its encoded bytes (JPEG passes through untouched)."""
    import tensorflow_datasets as tfds

    def walk(feature):
        if isinstance(feature, tfds.features.Image):
            return tfds.decode.SkipDecoding()
        if isinstance(feature, tfds.features.Dataset):
            return walk(feature.feature)
        if isinstance(feature, tfds.features.FeaturesDict):
            out = {}
            for k, v in feature.items():
                d = walk(v)
                if d is not None:
                    out[k] = d
            return out or None
        return None

    return walk(features) or {}


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}/{k}" if prefix else k, v, out)
    else:
        out[prefix] = value


@dataclass
class DecodedEpisode:
    """One RLDS episode: top-level values and per-step values stacked by '/'-path."""

    top: dict[str, Any]
    steps: dict[str, list]
    n_steps: int


def decode_episode(features, raw: bytes, decoders: dict[str, Any]) -> DecodedEpisode:
    """Decode one serialized episode with the builder's features; images stay encoded bytes."""
    try:
        example = features.deserialize_example_np(raw, decoders=decoders)
        steps_source = example.get("steps")
        if steps_source is None:
            raise EpisodeError("record has no 'steps'")
        steps: dict[str, list] = {}
        n = len(steps_source)
        for i in range(n):
            flat: dict[str, Any] = {}
            _flatten("", steps_source[i], flat)
            for k, v in flat.items():
                steps.setdefault(k, []).append(v)
        top: dict[str, Any] = {}
        _flatten("", {k: v for k, v in example.items() if k != "steps"}, top)
    except EpisodeError:
        raise
    except Exception as exc:
        raise EpisodeError(
            f"record does not decode with the builder's features: {type(exc).__name__}: {exc}".splitlines()[0][:300]
        ) from None
    return DecodedEpisode(top=top, steps=steps, n_steps=n)


def as_text(value: Any) -> str:
    """A language value as text: bytes, str, or an int array of UTF-8 codes (language_table)."""
    if value is None:
        return ""
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace").rstrip("\x00")
    if isinstance(value, str):
        return value
    arr = np.asarray(value)
    if arr.dtype.kind in "iu":
        codes = arr[arr != 0].astype(np.uint8).tobytes()
        return codes.decode("utf-8", errors="replace")
    if arr.dtype.kind in "SO" and arr.shape == ():
        return as_text(arr.item())
    return str(value)
