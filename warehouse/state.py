"""ROOT/publish.json: which lake version each published target holds, and which store it is.

    {"qdrant:local:qdrant": {"endpoint": "local:qdrant", "version": "v5", "store_id": "...", ...},
     "qdrant:http://qdrant:6333": {...}, "mongodb:mongodb://db:27017/rtcache/steps": {...}}

- An embedded store inside ROOT is named relative to it (`local:qdrant`), so a copied or moved root
  is self-contained: its appends write its own copy of the store.
- Any other target (a server, an embedded store outside ROOT) is checked before it is written: its
  identity point (warehouse/qdrant.py) must name this root as owner and the store id this file
  recorded. A copy of a root sharing the original's external store is refused, not silently mixed;
  an explicit `rtcache publish` takes a target over.
- No credential is ever written here (endpoints only, warehouse/secrets.py).

A malformed file is one error naming it."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Optional

from schemas.errors import RTCacheError
from warehouse.qdrant import QdrantTarget

STATE_FILE = "publish.json"
_VERSION = re.compile(r"^v[0-9]+$")


def state_path(root: str) -> Path:
    return Path(root) / STATE_FILE


def _checked(state: Any, path: Path) -> dict[str, Any]:
    if not isinstance(state, dict):
        raise RTCacheError(f"{path}: malformed publish state: not a JSON object")
    for key, value in state.items():
        if not isinstance(value, dict) or not isinstance(value.get("version"), str) or not _VERSION.match(value["version"]):
            raise RTCacheError(f"{path}: malformed publish state: entry {str(key)[:80]!r} has no version like v3")
    return state


def read_state(root: str) -> dict[str, Any]:
    path = state_path(root)
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RTCacheError(f"{path}: unreadable publish state: {str(exc).splitlines()[0][:120]}") from None
    return _checked(data, path)


def record_state(root: str, key: str, value: dict[str, Any]) -> None:
    """Read-modify-write of the state file under its own lock (appends may publish concurrently)."""
    import fcntl

    Path(root).mkdir(parents=True, exist_ok=True)
    with open(Path(root) / f".{STATE_FILE}.lock", "a+") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        try:
            state = read_state(root)
            old = state.get(key)
            # never move a target back: a slower concurrent publish of an older version loses
            if old and value.get("version") and int(old["version"][1:]) > int(value["version"][1:]):
                return
            state[key] = value
            path = state_path(root)
            tmp = path.with_suffix(f".tmp{os.getpid()}")
            tmp.write_text(json.dumps(state, indent=1))
            os.replace(tmp, path)
        finally:
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)


def published_version(root: str) -> Optional[str]:
    """The lake version most recently published anywhere (searches default to it)."""
    versions = [v["version"] for v in read_state(root).values()]
    return max(versions, key=lambda v: int(v[1:])) if versions else None


def state_version(root: str, key: str) -> Optional[str]:
    value = read_state(root).get(key)
    return value.get("version") if value else None


# --- Qdrant targets ----------------------------------------------------------------------------


def inside_root(root: str, path: str) -> Optional[str]:
    """`path` relative to ROOT when it lies inside it, else None."""
    root_path, resolved = Path(root).resolve(), Path(path).resolve()
    return str(resolved.relative_to(root_path)) if resolved == root_path or root_path in resolved.parents else None


def target_endpoint(root: str, target: QdrantTarget) -> str:
    """The target's name in publish.json: relative to ROOT for an embedded store inside it."""
    if target.url:
        return target.endpoint
    rel = inside_root(root, target.path)
    return f"local:{rel}" if rel is not None else f"local:{Path(target.path).resolve()}"


def target_key(root: str, target: QdrantTarget) -> str:
    return "qdrant:" + target_endpoint(root, target)


def is_external(root: str, target: QdrantTarget) -> bool:
    """A server, or an embedded store outside ROOT: shared by whoever names it."""
    return bool(target.url) or inside_root(root, target.path) is None


def target_from_endpoint(root: str, endpoint: str) -> QdrantTarget:
    if not endpoint.startswith("local:"):
        return QdrantTarget(url=endpoint)
    path = endpoint[len("local:") :]
    return QdrantTarget(path=str(Path(root) / path) if not os.path.isabs(path) else path)


def qdrant_targets_from_state(root: str) -> list[QdrantTarget]:
    """Qdrant targets this root was published to (an append keeps them in sync). MongoDB URIs are
    never stored (they may hold credentials): give them again."""
    return [target_from_endpoint(root, key[len("qdrant:") :]) for key in sorted(read_state(root)) if key.startswith("qdrant:")]


def check_identity(root: str, target: QdrantTarget, identity: Optional[dict], recorded: Optional[dict]) -> None:
    """Refuse to write into a store that is not this root's: one that another root owns (an
    external store shared with a copy of this root), or one other than the store publish.json says
    this root published to (replaced or wiped since)."""
    where = target_endpoint(root, target)
    this_root = str(Path(root).resolve())
    if is_external(root, target) and identity and identity.get("owner_root") != this_root:
        raise RTCacheError(
            f"Qdrant target {where} belongs to the root at {identity.get('owner_root')}, not {this_root} "
            f"(a copied or moved root?): publish to it explicitly (rtcache publish) to take it over"
        )
    if recorded and recorded.get("store_id") and (identity or {}).get("store_id") != recorded["store_id"]:
        held = (identity or {}).get("store_id") or "no RT-Cache identity"
        raise RTCacheError(
            f"Qdrant target {where} is not the store this root published to (it holds {held}; "
            f"{STATE_FILE} recorded {recorded['store_id']}): publish to it again (rtcache publish)"
        )
