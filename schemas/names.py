"""Names that become parts of paths (datasets, camera roles, encoders) follow one pattern, checked in
the spec schema and again wherever a path is built; and every path built from them must resolve
under the directory it was joined to.

The pattern: letters, digits, `_`, `.`, `-`, at most 128 characters, no leading dot (so no `..`, no
hidden files, no separators)."""

from __future__ import annotations

import re
from pathlib import Path

from schemas.errors import RTCacheError

NAME_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}$"
_NAME = re.compile(NAME_PATTERN)


def check_name(kind: str, value: object) -> str:
    """`value` if it is a valid name, else a one-line error naming what it was for."""
    if not isinstance(value, str) or not _NAME.match(value):
        shown = repr(value)[:80]
        raise RTCacheError(f"invalid {kind} name {shown}: use letters, digits, '_', '.', '-' (no leading dot, at most 128)")
    return value


def is_name(value: object) -> bool:
    return isinstance(value, str) and bool(_NAME.match(value))


def inside(base: str | Path, relative: str | Path) -> Path:
    """base / relative, refused unless it resolves under base (symlinks followed)."""
    base_path = Path(base).resolve()
    target = (base_path / relative).resolve()
    if target != base_path and base_path not in target.parents:
        raise RTCacheError(f"{relative}: path leaves {base_path}")
    return target
