"""The robot's side of `rtcache serve`: `ServeClient` (one websocket, msgpack-numpy requests,
reconnecting after the server went away) and `RemoteController`, which has exactly the in-process
controllers' interface (`name`, `horizon`, `decide(image, state) -> Decision`), so the sim, the
evaluation or a robot's loop runs through the server unchanged.

Imports numpy, msgpack and websockets, and the two small dataclasses a decision is made of
(runtime/decisions.py): nothing of the memory, the encoder or the lake."""

from __future__ import annotations

import itertools
import time
from dataclasses import asdict, is_dataclass
from typing import Any, Iterable, Optional

import numpy as np

from runtime.decisions import Decision, Replayed
from schemas.errors import RTCacheError
from serve.wire import MAX_MESSAGE_BYTES, pack, unpack


class ServeClient:
    """Requests to one server. A call that finds no connection (first use, or after the server
    went away) connects, retrying for `connect_s`; a connection lost during a call is a one-line
    RTCacheError for that call, and the next call reconnects."""

    def __init__(self, url: str, token: Optional[str] = None, timeout_s: float = 30.0, connect_s: float = 5.0):
        self.url, self.token, self.timeout_s, self.connect_s = url, token, timeout_s, connect_s
        self._ws = None
        self._ids = itertools.count(1)

    def _connect(self):
        from websockets.sync.client import connect

        deadline = time.monotonic() + self.connect_s
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        while True:
            try:
                return connect(
                    self.url,
                    additional_headers=headers,
                    max_size=MAX_MESSAGE_BYTES,
                    compression=None,
                    open_timeout=self.connect_s,
                )
            except Exception as exc:  # refused, reset, handshake rejected: retried until the deadline
                if time.monotonic() > deadline:
                    raise RTCacheError(
                        f"no rtcache server answers at {self.url} ({type(exc).__name__}: {str(exc)[:160]})"
                    ) from None
                time.sleep(0.1)

    def request(self, op: str, **fields: Any) -> dict:
        if self._ws is None:
            self._ws = self._connect()
        rid = next(self._ids)
        try:
            self._ws.send(pack({"op": op, "id": rid, **fields}))
            reply = unpack(self._ws.recv(timeout=self.timeout_s))
        except RTCacheError:
            raise
        except TimeoutError:
            self.close()
            raise RTCacheError(f"the rtcache server at {self.url} did not answer within {self.timeout_s:g} s") from None
        except Exception as exc:  # the connection broke mid-request: this call fails, the next reconnects
            self.close()
            raise RTCacheError(
                f"the rtcache server at {self.url} went away during the request ({type(exc).__name__}); the next call reconnects"
            ) from None
        if not reply.get("ok"):
            raise RTCacheError(f"rtcache server: {reply.get('error', 'no reason given')}")
        return reply

    def search(self, image: Optional[np.ndarray] = None, vector: Optional[np.ndarray] = None, **fields: Any) -> dict:
        payload = dict(fields)
        if vector is not None:
            payload["vector"] = np.asarray(vector, np.float32)
        elif image is not None:
            payload["image"] = np.ascontiguousarray(image, np.uint8)
        return self.request("search", **payload)

    def close(self) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:  # closing a broken connection may fail; it is gone either way
                pass
            self._ws = None


class RemoteController:
    """A controller that decides on the server: the same spec (runtime/factory.py ControllerSpec)
    and the same answers as `make_controller(spec, ...)` in-process, for the same memory."""

    def __init__(self, client: ServeClient, spec, exclude: Iterable[str] = (), version: Optional[str] = None):
        self.client = client
        self.spec = asdict(spec) if is_dataclass(spec) else dict(spec)
        self.name = self.spec["kind"]
        self.horizon = int(self.spec.get("horizon", 3)) if self.name == "rtcache" else 1
        self.exclude = sorted(exclude)
        self.version = version

    def decide(self, image: np.ndarray, state: Optional[np.ndarray] = None) -> Decision:
        fields: dict[str, Any] = {"controller": self.spec, "image": np.ascontiguousarray(image, np.uint8)}
        if state is not None:
            fields["state"] = np.asarray(state, np.float32)
        if self.exclude:
            fields["exclude"] = self.exclude
        if self.version:
            fields["version"] = self.version
        started = time.perf_counter()
        reply = self.client.request("decide", **fields)
        timing = dict(reply["timing_ms"])
        timing["round_trip"] = (time.perf_counter() - started) * 1e3
        return Decision(
            np.asarray(reply["actions"], np.float64).reshape(-1, 3),
            timing,
            [Replayed(**n) for n in reply["neighbours"]],
            reply.get("confidence"),
            bool(reply.get("abstained", False)),
            bool(reply.get("fell_back", False)),
        )
