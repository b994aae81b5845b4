"""Episode identity and duplicate content, decided for a whole dataset before any episode is unified.

The rule (IDENTITY_SCHEME, part of every dataset's input hash):

1. Content: two records with the same bytes (sha1 of the serialized episode) are one episode read
   twice (two splits, two shards, two folders, an append of episodes the dataset already holds).
   The first in reading order (split order of dataset_info.json, shard, record; episodes already in
   the lake come before all) lands; every other copy is a `duplicates` row naming it.
2. Identifiers: the source's own identifiers, in the spec's `episode_keys` order (default
   `episode_id`, `episode_metadata/file_path`, `episode_metadata/episode_id`, those present), each
   as text (integers in decimal, bytes as UTF-8), joined with ":".
   e.g. `/data/bridge/raw/2023-04-01/traj_group0.npy:3`
3. When the identifiers are missing or empty, or do not tell two different episodes apart (another
   record of the dataset, or an episode already in the lake, has the same identifiers), the record's
   content hash is added: `<identifiers>#<12 hex of sha1>`, or `<20 hex of sha1>` alone with no
   identifiers. An id never changes once it landed, so appends stay idempotent.

Pure functions: the ingest pipeline calls them on the episode keys it read first."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping, Optional, Sequence

import numpy as np

IDENTITY_SCHEME = "2"  # 1: ad-hoc (first key found, file_path + hash); 2: this module
JOIN = ":"
HASH_MARK = "#"


@dataclass(frozen=True)
class EpisodeKey:
    """What the first pass over a shard knows of one record: where it is, its content hash and its
    source identifiers (None: the record has none, or could not be parsed)."""

    dataset: str
    source: str
    split: str
    split_order: int
    shard: str
    shard_index: int
    index: int
    sha1: str
    identifiers: Optional[str]

    @property
    def reference(self) -> str:
        return f"{self.shard}#{self.index}"

    @property
    def order(self) -> tuple:
        return (self.split_order, self.shard_index, self.index)


@dataclass(frozen=True)
class Identity:
    """The decision for one record: land as `episode_id`, or skip as a copy of `duplicate_of`."""

    episode_id: Optional[str] = None
    duplicate_of: Optional[str] = None

    @property
    def is_duplicate(self) -> bool:
        return self.duplicate_of is not None


def value_text(value) -> str:
    """One identifier value as text: bytes as UTF-8, integers in decimal, arrays element-wise."""
    if value is None:
        return ""
    if isinstance(value, (bytes, bytearray)):
        return bytes(value).decode("utf-8", errors="replace").rstrip("\x00")
    if isinstance(value, str):
        return value
    arr = np.asarray(value)
    if arr.ndim == 0:
        item = arr.item()
        if isinstance(item, bytes):
            return value_text(item)
        if isinstance(item, bool):
            return "1" if item else "0"
        if isinstance(item, (int, np.integer)):
            return str(int(item))
        return str(item)
    return "/".join(value_text(v) for v in arr.reshape(-1))


def compose_identifiers(values: Sequence) -> Optional[str]:
    """The identifiers present, in order, joined; None when there are none (or all are empty)."""
    parts = [value_text(v) for v in values if v is not None]
    parts = [p for p in parts if p]
    return JOIN.join(parts) if parts else None


def with_hash(identifiers: Optional[str], sha1: str) -> str:
    return f"{identifiers}{HASH_MARK}{sha1[:12]}" if identifiers else sha1[:20]


def assign_identities(keys: Iterable[EpisodeKey], existing: Mapping[str, str] = {}) -> dict[str, Identity]:
    """Identity of every record of one dataset, by reference (shard#index).

    `existing` maps the dataset's episode ids already in the lake to their content hash (an append);
    those ids are taken, and their content is already present."""
    ordered = sorted(keys, key=lambda k: k.order)
    landed_by_sha = {sha: ep for ep, sha in existing.items()}
    out: dict[str, Identity] = {}
    originals: list[EpisodeKey] = []
    for k in ordered:
        if k.sha1 in landed_by_sha:
            out[k.reference] = Identity(duplicate_of=landed_by_sha[k.sha1])
            continue
        landed_by_sha[k.sha1] = ""  # filled below, once its id is known
        originals.append(k)
    uses: dict[Optional[str], int] = {}
    for k in originals:
        uses[k.identifiers] = uses.get(k.identifiers, 0) + 1
    taken = set(existing)
    for k in originals:
        unique = k.identifiers is not None and uses[k.identifiers] == 1 and k.identifiers not in taken
        episode_id = k.identifiers if unique else with_hash(k.identifiers, k.sha1)
        out[k.reference] = Identity(episode_id=episode_id)
        landed_by_sha[k.sha1] = episode_id
    for k in ordered:  # copies read before their original's id was known
        ident = out[k.reference]
        if ident.is_duplicate and ident.duplicate_of == "":
            out[k.reference] = Identity(duplicate_of=landed_by_sha[k.sha1])
    return out
