"""Retries with exponential backoff for remote stores; the final error is one line naming the endpoint."""

from __future__ import annotations

import logging
import os
import time
from typing import Callable, Optional, TypeVar

from schemas.errors import RTCacheError

T = TypeVar("T")
log = logging.getLogger("rtcache.warehouse")


class StoreUnavailableError(RTCacheError):
    """A Qdrant or MongoDB endpoint could not be reached after retries."""


def with_retries(
    fn: Callable[[], T],
    endpoint: str,
    what: str,
    attempts: Optional[int] = None,
    base_delay_s: float = 0.5,
    retry_on: tuple[type[BaseException], ...] = (Exception,),
) -> T:
    """fn(), retried with exponential backoff; attempts default to $RTCACHE_RETRY_ATTEMPTS (4)."""
    attempts = attempts or max(1, int(os.environ.get("RTCACHE_RETRY_ATTEMPTS", "4")))
    delay = base_delay_s
    for attempt in range(1, attempts + 1):
        try:
            return fn()
        except RTCacheError:
            raise
        except retry_on as exc:
            if attempt == attempts:
                cause = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
                raise StoreUnavailableError(f"{what} at {endpoint} unreachable after {attempts} attempts: {cause}") from None
            log.warning("%s at %s failed (attempt %d/%d), retrying in %.1fs", what, endpoint, attempt, attempts, delay)
            time.sleep(delay)
            delay *= 2
    raise AssertionError("unreachable")
