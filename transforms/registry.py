"""The adapter registry: per-dataset quirks as data (registry.json), one `DatasetSpec` per row."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Mapping

from schemas.errors import RTCacheError
from schemas.spec import DatasetSpec, spec_from_dict

REGISTRY_PATH = Path(__file__).with_name("registry.json")


@lru_cache(maxsize=1)
def registry() -> Mapping[str, DatasetSpec]:
    """All registry rows by dataset name, each validated like a user spec."""
    rows = json.loads(REGISTRY_PATH.read_text())["datasets"]
    specs = [spec_from_dict(row, origin=f"{REGISTRY_PATH.name}[{row.get('name')}]") for row in rows]
    return {s.name: s for s in specs}


def resolve_specs(overrides: Iterable[DatasetSpec] = ()) -> dict[str, DatasetSpec]:
    """The registry with user specs layered on top (a spec overrides the row of the same name)."""
    merged = dict(registry())
    seen: set[str] = set()
    for spec in overrides:
        if spec.name in seen:
            raise RTCacheError(f"two --spec files define dataset {spec.name!r}")
        seen.add(spec.name)
        merged[spec.name] = spec
    return merged
