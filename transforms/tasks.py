"""The units of work the pipelines take, as plain dataclasses: importing them costs no Beam, so
the flows that plan work (and skip it when nothing changed) stay light."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from transforms.rlds import Shard


@dataclass(frozen=True)
class ShardTask:
    """One shard to read, with everything a worker needs to unify its episodes."""

    dataset: str
    source: str
    shard: Shard
    input_hash: str
    split_order: int = 0  # the split's place in dataset_info.json: earlier splits' copies land
    identities: Optional[dict] = None  # record index -> Identity, decided before the unify pass


@dataclass(frozen=True)
class FramesTask:
    """One frames file of the lake to embed."""

    dataset: str
    path: str  # absolute
    rel_path: str  # as in the manifest


@dataclass(frozen=True)
class EmbeddingsTask:
    dataset: str
    path: str


@dataclass(frozen=True)
class IndexParams:
    encoder: str
    sample_size: int
    sampling: str  # random | cluster
    seed: int
    clusters: int = 16
    ann_kind: str = "ivf-rabitq"  # the full-memory segments' index (lake/ann.py KINDS); not part of the samples' key

    def key(self) -> str:
        return f"{self.encoder}|S{self.sample_size}|{self.sampling}|seed{self.seed}|k{self.clusters}"
