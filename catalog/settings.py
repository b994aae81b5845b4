"""What a root remembers between commands (`ROOT/rtcache.json`): where its model weights came from, so
that `search`, `append`, `embed`, `sim` and `eval` find them without `--model-dir` again.

Written by the embed stage (embed, build, append, eval) with the directory it loaded the weights from
and each encoder's weights hash; read by every command that loads an encoder. The hash the lake's
manifest records is what is checked (a remembered directory whose weights changed is refused where
it is used), so this file only says where to look."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Optional

from schemas.defaults import MODEL_DIR_ENV
from schemas.errors import RTCacheError

SETTINGS = "rtcache.json"
SIM_MODELS = ("sim", "models")  # where `rtcache eval` writes tiny random models when given none


def read_settings(root: str | Path) -> dict[str, Any]:
    path = Path(root) / SETTINGS
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RTCacheError(f"{path}: unreadable root settings: {str(exc)[:120]}") from None
    if not isinstance(doc, dict):
        raise RTCacheError(f"{path}: malformed root settings: not a JSON object")
    return doc


def remember_model_dir(root: str | Path, model_dir: Optional[str], encoder: str, weights_hash: str) -> None:
    """Record the directory an encoder's weights were loaded from (None: the Hugging Face cache)."""
    if not model_dir:
        return
    settings = read_settings(root)
    settings["model_dir"] = str(Path(model_dir).resolve())
    settings.setdefault("weights", {})[encoder] = weights_hash
    path = Path(root) / SETTINGS
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{SETTINGS}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(settings, indent=1, sort_keys=True))
    os.replace(tmp, path)


def model_dir_candidates(root: Optional[str | Path], given: Optional[str]) -> list[tuple[str, str]]:
    """Where weights are looked for, in order, as (directory, why): --model-dir, $RTCACHE_MODEL_DIR,
    the directory this root remembers, the evaluation's tiny models under ROOT/sim/models."""
    out = []
    if given:
        out.append((given, "--model-dir"))
    if os.environ.get(MODEL_DIR_ENV):
        out.append((os.environ[MODEL_DIR_ENV], f"${MODEL_DIR_ENV}"))
    if root is not None:
        remembered = read_settings(root).get("model_dir")
        if remembered:
            out.append((str(remembered), f"remembered in {Path(root) / SETTINGS}"))
        sim = Path(root).joinpath(*SIM_MODELS)
        if (sim / ".complete").exists():
            out.append((str(sim), "the evaluation's tiny models"))
    return out


def model_dir_for(root: Optional[str | Path], given: Optional[str]) -> Optional[str]:
    """The first candidate directory (None: only the Hugging Face cache is left)."""
    found = model_dir_candidates(root, given)
    return found[0][0] if found else None
