"""Store credentials never travel as plain values: not in flow parameters (Prefect stores those in
its database), logs, manifests, publish.json or artifacts.

- A MongoDB URI given on the command line (or in $RTCACHE_MONGO_URI) reaches the flows as a
  `pydantic.SecretStr`, which Prefect records as `**********`; it is revealed only to open the
  connection.
- A deployment (prefect.yaml) passes `mongo_uri: "prefect-secret:<block name>"`: the flow's task reads
  the URI from that Prefect Secret block on the worker (flows/secrets.py) just before the connection
  opens; this module never imports Prefect, so the runtime can use the stores without it.
- Whatever is shown or recorded is `endpoint(uri)`: host, port and path, no user, no password."""

from __future__ import annotations

import os
import re
from typing import Optional, Sequence, Union
from urllib.parse import urlsplit

from schemas.errors import RTCacheError

SECRET_BLOCK = "prefect-secret:"
MONGO_ENV = "RTCACHE_MONGO_URI"

SecretLike = Union[str, "SecretStr", None]  # noqa: F821 (pydantic's, imported where used)


def as_secret(value: Optional[str]):
    """A credential as a SecretStr (None stays None), for flow parameters."""
    if value is None:
        return None
    from pydantic import SecretStr

    return value if isinstance(value, SecretStr) else SecretStr(value)


def reveal(value: SecretLike) -> Optional[str]:
    """The plain credential: a SecretStr's value or the string itself. A Prefect Secret block
    reference must have been resolved by the flow that received it (flows/secrets.py): this layer
    never talks to Prefect."""
    if value is None:
        return None
    plain = value.get_secret_value() if hasattr(value, "get_secret_value") else str(value)
    if plain.startswith(SECRET_BLOCK):
        raise RTCacheError(
            f"{SECRET_BLOCK}{plain[len(SECRET_BLOCK) :]!s}: a Prefect Secret block reference reached a store "
            "unresolved (resolve it with flows.secrets.resolve_secret_block)"
        )
    return plain


def mongo_uri_from(option: Optional[str]):
    """The --mongo-uri option, else $RTCACHE_MONGO_URI, as a secret (None: no MongoDB)."""
    return as_secret(option or os.environ.get(MONGO_ENV) or None)


def endpoint(uri: SecretLike) -> str:
    """What may be shown of a store URI: scheme, host(s), port and path; never user or password."""
    plain = reveal(uri) if uri is not None else ""
    if not plain:
        return ""
    parts = urlsplit(plain)
    hosts = parts.netloc.rsplit("@", 1)[-1]
    return f"{parts.scheme}://{hosts}{parts.path}" if parts.scheme else hosts


# what a log line may not show: a URL's userinfo, and the value of any option or KEY=VALUE whose name
# says it holds a secret
_USERINFO = re.compile(r"([A-Za-z][A-Za-z0-9+.-]*://)[^/?#\s@]+@")
_SECRET_NAME = re.compile(r"(pass(word|wd)?|secret|token|api[_-]?key|credential|auth)", re.IGNORECASE)
REDACTED = "***"


def redact(text: str) -> str:
    """`text` with every URL's user and password replaced by ***, and KEY=VALUE pairs whose KEY names
    a secret (password, token, api key, ...) shown as KEY=***."""
    text = _USERINFO.sub(lambda m: m.group(1) + REDACTED + "@", text)
    return re.sub(r"\S*=\S*", lambda m: _redact_pairs(m.group(0)), text)


def _redact_pairs(word: str) -> str:
    parts = word.split("=")
    for i, key in enumerate(parts[:-1]):
        if _SECRET_NAME.search(key):
            return "=".join(parts[: i + 1]) + "=" + REDACTED
    return word


def redact_argv(argv: Sequence[str]) -> list[str]:
    """A command line as it may be logged: `redact` on every word, and the word after an option whose
    name says it holds a secret (`--mongo-uri`, `--token`, `--api-key`, ...) replaced by ***."""
    out: list[str] = []
    hide_next = False
    for word in argv:
        if hide_next:
            out.append(REDACTED)
            hide_next = False
            continue
        if word.startswith("--") and "=" not in word and (_SECRET_NAME.search(word) or word == "--mongo-uri"):
            hide_next = True
        if word.startswith("--mongo-uri="):
            word = "--mongo-uri=" + REDACTED
        out.append(redact(word))
    return out
