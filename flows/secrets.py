"""Prefect Secret blocks behind store credentials: a deployment passes `mongo_uri:
"prefect-secret:<block name>"`, and the task that opens the connection reads the block on the worker
(the plain URI never becomes a flow parameter). The only Prefect-aware part of credential handling;
the rest is warehouse/secrets.py."""

from __future__ import annotations

from schemas.errors import RTCacheError
from warehouse.secrets import SECRET_BLOCK, SecretLike, as_secret


def resolve_secret_block(value: SecretLike):
    """`value` as a SecretStr, with a `prefect-secret:<name>` reference replaced by the block's value."""
    if value is None:
        return None
    plain = value.get_secret_value() if hasattr(value, "get_secret_value") else str(value)
    if not plain.startswith(SECRET_BLOCK):
        return as_secret(plain)
    from prefect.blocks.system import Secret

    name = plain[len(SECRET_BLOCK) :]
    try:
        return as_secret(str(Secret.load(name).get()))
    except ValueError as exc:
        raise RTCacheError(f"Prefect Secret block {name!r} cannot be read: {str(exc).splitlines()[0][:120]}") from None
