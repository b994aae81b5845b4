"""Planning an ingest: resolve and check every source before any work starts, and derive the input
hash of each dataset (shard checksums + spec + schema version) that its lake version hash is made of."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Iterable, Optional, Sequence

from schemas.errors import SourceError
from schemas.lake import LAKE_SCHEMA_VERSION, TARGET_HZ
from schemas.spec import DatasetSpec
from transforms.features import check_spec, read_features
from transforms.identity import IDENTITY_SCHEME
from transforms.images import JPEG_QUALITY
from transforms.rlds import Source, resolve_source
from transforms.tasks import ShardTask


@dataclass(frozen=True)
class DatasetPlan:
    source: Source
    spec: DatasetSpec
    input_hash: str

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def filter_reason(self) -> Optional[str]:
        return self.spec.filter_reason

    def tasks(self) -> list[ShardTask]:
        order = {split: i for i, split in enumerate(self.source.splits)}
        return [
            ShardTask(self.name, self.source.path, shard, self.input_hash, order.get(shard.split, 0))
            for shard in self.source.shards
        ]

    def input_record(self) -> dict:
        return {
            "dataset": self.name,
            "path": self.source.path,
            "version": self.source.version,
            "splits": list(self.source.splits),
            "shards": [
                {"file": s.name, "split": s.split, "records": s.expected_records, "bytes": s.size, "sha256": s.sha256}
                for s in self.source.shards
            ],
        }


def dataset_input_hash(source: Source, spec: DatasetSpec) -> str:
    """Same shards (by content, not path) + same spec + same schema and identity rule -> same hash."""
    blob = {
        "schema": LAKE_SCHEMA_VERSION,
        "identity": IDENTITY_SCHEME,
        "target_hz": TARGET_HZ,
        "jpeg_quality": JPEG_QUALITY,
        "spec": spec.config_hash(),
        "shards": [[s.split, s.index, s.expected_records, s.sha256] for s in source.shards],
    }
    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()


def _no_spec(name: str, given: Sequence[str]) -> str:
    if not given:
        return f"dataset {name!r} has no registry entry and no --spec file (write one: rtcache spec init --source DIR)"
    names = ", ".join(repr(n) for n in given)
    return (
        f"dataset {name!r} (its dataset_info.json's name) has no registry entry, and the --spec files name {names}: "
        f"a spec's `name` must be the builder's"
    )


def plan_ingest(
    source_dirs: Iterable[str],
    specs: dict[str, DatasetSpec],
    splits: Optional[Sequence[str]] = None,
    given: Sequence[str] = (),
) -> list[DatasetPlan]:
    """Resolve every source (every split, or the named ones) and check its spec against the
    builder's features.json; raise SourceError (naming the path) on the first unusable one.
    `given`: the names of the --spec files, for the error when none matches a builder's name."""
    plans: list[DatasetPlan] = []
    seen: dict[str, str] = {}
    dirs = list(source_dirs)
    if not dirs:
        raise SourceError("--source", "no source directory given")
    for directory in dirs:
        source = resolve_source(directory, splits)
        spec = specs.get(source.name)
        if spec is None:
            raise SourceError(source.path, _no_spec(source.name, given))
        check_spec(spec, read_features(source.path), repr(spec.name))
        if source.name in seen:
            raise SourceError(source.path, f"dataset {source.name!r} is also given by {seen[source.name]}")
        seen[source.name] = source.path
        plans.append(DatasetPlan(source, spec, dataset_input_hash(source, spec)))
    return plans
