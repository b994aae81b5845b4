"""Store credentials never travel as plain values: not in flow parameters (Prefect stores those in
its database), logs, manifests, publish.json or artifacts.

- A MongoDB URI given on the command line (or in $RTCACHE_MONGO_URI) reaches the flows as a
  `pydantic.SecretStr`, which Prefect records as `**********`; it is revealed only to open the
  connection.
- A deployment (prefect.yaml) passes `mongo_uri: "prefect-secret:<block name>"`: the URI is read from
  that Prefect Secret block on the worker when the connection opens.
- Whatever is shown or recorded is `endpoint(uri)`: host, port and path, no user, no password."""

from __future__ import annotations

import os
from typing import Optional, Union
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
    """The plain credential: a SecretStr's value, a Secret block's value, or the string itself."""
    if value is None:
        return None
    plain = value.get_secret_value() if hasattr(value, "get_secret_value") else str(value)
    if plain.startswith(SECRET_BLOCK):
        from prefect.blocks.system import Secret

        name = plain[len(SECRET_BLOCK):]
        try:
            plain = str(Secret.load(name).get())
        except ValueError as exc:
            raise RTCacheError(f"Prefect Secret block {name!r} cannot be read: {str(exc).splitlines()[0][:120]}") from None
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
