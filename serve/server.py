"""`rtcache serve`: one long-lived process that opens the memory once (memory-mapped), loads the
encoder once, and answers `search` and `decide` over a websocket with msgpack-encoded numpy
(serve/wire.py), following the lake as appends land.

Why a websocket with msgpack-numpy (what openpi serves its policies with): a robot's control loop
sends a frame and waits for actions 5-10 times a second, so the connection stays open (no TCP or
HTTP handshake per decision, unlike REST), frames travel as raw arrays or JPEG bytes with no base64
(unlike JSON), and a client is one small library (`websockets`, `msgpack`) instead of generated
gRPC stubs. Health and readiness are plain HTTP GETs on the same port (`/healthz`, `/readyz`,
`/info`), for a process supervisor or a load balancer.

- Versions: the newest committed version is served; a poller (every RTCACHE_SERVE_POLL_S, 0.25 s)
  opens a newer one beside the served one and swaps it in only once it opened, so no request fails
  or waits during the switch; a version that cannot be opened (a malformed manifest, a missing file)
  leaves the last good one served and is reported by `/info` and every reply's `reload_error`. A
  request may pin a version (`"version": "v3"`); a few pinned versions stay open (LRU).
- Compute: requests are answered one at a time, in arrival order, on the event loop's thread
  (numpy and torch use the cores; every client waits its turn). Handing each request to a worker
  thread cost ~0.4 ms a request in thread switches (bench/serve.py at 1M: overhead 1.05 -> 0.68 ms warm)
  and bought nothing: a request cannot be cancelled half-way in either design, so its time is
  bounded by its inputs instead (REQUEST_BOUNDS, a 4K image).
- Safety: binds 127.0.0.1 by default; any other address needs $RTCACHE_SERVE_TOKEN, which every
  request's handshake must carry (`Authorization: Bearer ...`, compared in constant time). A message
  is at most serve/wire.py's MAX_MESSAGE_BYTES (a raw 4K RGB frame), an encoded image at most 4K
  pixels, k, m and n at most REQUEST_BOUNDS; a bad request gets a one-line error and the server
  keeps serving. Nothing a request carries names a file: images come as bytes or arrays, versions
  by id."""

from __future__ import annotations

import asyncio
import collections
import hmac
import http
import ipaddress
import json
import os
import signal
import statistics
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from schemas.errors import RTCacheError
from serve.wire import MAX_IMAGE_PIXELS, MAX_MESSAGE_BYTES, pack, unpack

TOKEN_ENV = "RTCACHE_SERVE_TOKEN"
POLL_ENV = "RTCACHE_SERVE_POLL_S"
PINNED_OPEN = 4  # pinned versions kept open besides the served one
REQUEST_BOUNDS = {"k": 1000, "m": 100, "n": 100}  # what one request may ask for: its time is bounded by them


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def one_line(exc: BaseException, limit: int = 500) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[: limit - 2] + " …"


@dataclass
class Opened:
    """One version opened for serving: its memory, step records and the controllers built on it."""

    memory: Any
    records: Any
    opened_s: float
    controllers: dict = field(default_factory=dict)


class MemoryService:
    """What the server serves: the encoder, the newest version (followed as appends land), pinned
    versions, and a controller per (version, spec, excluded datasets)."""

    def __init__(
        self,
        root: str,
        encoder_name: str,
        encoder,
        weights_hash: str,
        where: tuple[str, ...] = (),
        cold_wait_ms: Optional[float] = None,
    ):
        self.root, self.encoder_name, self.encoder = root, encoder_name, encoder
        self.weights_hash, self.where = weights_hash, where
        self.lock = threading.Lock()
        self.pinned: collections.OrderedDict[tuple[str, frozenset], Opened] = collections.OrderedDict()
        self.reload_error: Optional[str] = None
        self.started = time.time()
        self.latency_ms: dict[str, collections.deque] = collections.defaultdict(lambda: collections.deque(maxlen=2000))
        self.stage_ms: dict[str, collections.deque] = collections.defaultdict(lambda: collections.deque(maxlen=2000))
        self.requests: collections.Counter = collections.Counter()
        self.default_mode: Optional[str] = None  # `rtcache serve --mode`: a search request's mode when it names none
        self.cold_wait_ms = cold_wait_ms  # `rtcache serve --cold-wait-ms`: every opened memory's (runtime/memory.py)
        self.current = self._open(None, frozenset())

    # --- versions --------------------------------------------------------------------------------
    def _open(self, version: Optional[str], exclude: frozenset) -> Opened:
        from runtime.factory import make_record_store
        from runtime.memory import Memory

        t0 = time.perf_counter()
        memory = Memory.open(self.root, self.encoder_name, version)
        memory.check_weights(self.weights_hash, self.where)
        memory.cold_wait_ms = self.cold_wait_ms
        if exclude:
            memory.exclude_datasets(set(exclude))
        return Opened(memory, make_record_store(self.root, memory.version.id), time.perf_counter() - t0)

    def newest_seq(self) -> Optional[int]:
        """The newest manifest's sequence number, from the file names alone (no manifest read)."""
        from lake.files import lake_dir

        names = sorted((lake_dir(self.root) / "versions").glob("[0-9]*.json"))
        return int(names[-1].stem) if names else None

    def refresh(self) -> bool:
        """Open the newest version when it is newer than the served one, then swap it in; True when
        it did. A version that cannot be opened leaves the served one in place (reload_error)."""
        seq = self.newest_seq()
        if seq is None or seq <= self.current.memory.version.seq:
            return False
        try:
            opened = self._open(None, frozenset())
        except Exception as exc:  # any failure to open is the new version's: keep serving the last good one
            self.reload_error = f"version #{seq} not served ({type(exc).__name__}: {one_line(exc, 300)}); serving {self.current.memory.version.id}"
            return False
        if opened.memory.version.seq < seq:  # the newest could not be read as the current one
            self.reload_error = f"version #{seq} not served yet; serving {opened.memory.version.id}"
        else:
            self.reload_error = None
        self.current = opened  # one reference assignment: a request sees the old or the new, whole
        return True

    def opened(self, version: Optional[str], exclude: frozenset = frozenset()) -> Opened:
        current = self.current
        if version in (None, current.memory.version.id) and not exclude:
            return current
        if version is None:
            version = current.memory.version.id
        key = (version, exclude)
        with self.lock:
            if key in self.pinned:
                self.pinned.move_to_end(key)
                return self.pinned[key]
        opened = self._open(version, exclude)
        with self.lock:
            self.pinned[key] = opened
            while len(self.pinned) > PINNED_OPEN:
                self.pinned.popitem(last=False)
        return opened

    # --- requests --------------------------------------------------------------------------------
    def _image(self, req: dict) -> np.ndarray:
        if "image" in req:
            img = req["image"]
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise RTCacheError("image: a uint8 array of shape (height, width, 3) is expected")
            if img.shape[0] * img.shape[1] > MAX_IMAGE_PIXELS:
                raise RTCacheError(f"image: {img.shape[1]}x{img.shape[0]} is over {MAX_IMAGE_PIXELS} pixels (4K)")
            return img
        if "image_bytes" in req:
            import io

            from PIL import Image

            data = req["image_bytes"]
            if not isinstance(data, (bytes, bytearray)):
                raise RTCacheError("image_bytes: JPEG or PNG bytes are expected")
            try:
                with Image.open(io.BytesIO(data)) as im:
                    if im.width * im.height > MAX_IMAGE_PIXELS:
                        raise RTCacheError(f"image_bytes: {im.width}x{im.height} is over {MAX_IMAGE_PIXELS} pixels (4K)")
                    return np.asarray(im.convert("RGB"))
            except RTCacheError:
                raise
            except Exception as exc:  # any decoder error is the image's
                raise RTCacheError(f"image_bytes: not a readable image ({type(exc).__name__})") from None
        raise RTCacheError("the request needs an image (a uint8 array), image_bytes (JPEG/PNG) or, for search, a vector")

    def _state(self, req: dict) -> Optional[np.ndarray]:
        state = req.get("state")
        if state is None:
            return None
        arr = np.asarray(state, np.float32).reshape(-1)
        if arr.shape != (3,) or not np.all(np.isfinite(arr)):
            raise RTCacheError("state: three finite numbers (the end-effector position) are expected")
        return arr

    def search(self, req: dict) -> dict:
        from runtime.search import SearchParams, StateQuery, search_vector

        given = dict(req.get("params") or {})
        if self.default_mode and "mode" not in given:
            given["mode"] = self.default_mode
        params = _bounded(_params(SearchParams, given))
        opened = self.opened(req.get("version"), frozenset(req.get("exclude") or ()))
        timing: dict[str, float] = {}
        if "vector" in req:
            vector = np.asarray(req["vector"], np.float32).reshape(-1)
        else:
            image = self._image(req)
            if self.encoder is None:
                raise RTCacheError("this server loads no encoder (--no-encoder): send an embedding vector")
            t0 = time.perf_counter()
            vector = self.encoder.embed([image])[0]
            timing["embed"] = round((time.perf_counter() - t0) * 1e3, 3)
        state = self._state(req)
        query = StateQuery(state, str(req.get("state_dataset") or "")) if state is not None else None
        opened.memory.check_query(vector, params.camera)
        result = search_vector(opened.memory, opened.records, vector, params, state=query)
        result["timing_ms"] = {**timing, **result["timing_ms"]}
        return result

    def decide(self, req: dict) -> dict:
        from runtime.factory import ControllerSpec, make_controller
        from runtime.search import SearchParams

        spec_doc = dict(req.get("controller") or {})
        search = _params(SearchParams, spec_doc.pop("search", None) or {})
        spec = _params(ControllerSpec, spec_doc, search=_bounded(search))
        if spec.kind == "br":  # its policy is a file of the evaluation's ROOT, not a request's to name
            raise RTCacheError("the br baseline runs in-process (rtcache eval without --server)")
        if not 1 <= spec.horizon <= REQUEST_BOUNDS["n"]:
            raise RTCacheError(f"horizon must be 1 to {REQUEST_BOUNDS['n']}")
        if self.encoder is None:
            raise RTCacheError("this server loads no encoder (--no-encoder): decide needs one")
        opened = self.opened(req.get("version"), frozenset(req.get("exclude") or ()))
        key = repr(spec)
        ctrl = opened.controllers.get(key)
        if ctrl is None:
            ctrl = opened.controllers[key] = make_controller(spec, opened.memory, opened.records, self.encoder)
        decision = ctrl.decide(self._image(req), self._state(req))
        return {
            "actions": np.asarray(decision.actions, np.float64),
            "timing_ms": {k: round(float(v), 3) for k, v in decision.timing_ms.items()},
            "neighbours": [asdict(n) for n in decision.neighbours],
            "horizon": ctrl.horizon,
            "version": opened.memory.version.id,
            "confidence": decision.confidence,
            "abstained": decision.abstained,
            "fell_back": decision.fell_back,
        }

    def info(self) -> dict:
        memory = self.current.memory
        frames = sum(int(r.frames) for r in memory.version.datasets.values())
        lat = {
            op: {"n": len(v), "p50_ms": round(statistics.median(v), 3), "p99_ms": round(float(np.percentile(v, 99)), 3)}
            for op, v in self.latency_ms.items()
            if v
        }
        return {
            "root": self.root,
            "version": memory.version.id,
            "encoder": self.encoder_name,
            "frames": frames,
            "datasets": len(memory.version.datasets),
            "cameras": memory.cameras,
            "uptime_s": round(time.time() - self.started, 1),
            "requests": dict(self.requests),
            "latency_ms": lat,
            "stage_p50_ms": {k: round(statistics.median(v), 3) for k, v in self.stage_ms.items() if v},
            "open_s": round(self.current.opened_s, 3),
            "cold_wait_ms": self.cold_wait_ms,
            "reload_error": self.reload_error,
            "pinned": [v for v, _ in self.pinned],
        }

    def record(self, op: str, ms: float, result: dict) -> None:
        self.requests[op] += 1
        self.latency_ms[op].append(ms)
        for stage, value in (result.get("timing_ms") or {}).items():
            self.stage_ms[stage].append(float(value))


def _bounded(params):
    for name, most in REQUEST_BOUNDS.items():
        if getattr(params, name) > most:
            raise RTCacheError(f"{name} is at most {most} in a served request (got {getattr(params, name)})")
    return params


def _params(cls, doc: dict, **fixed):
    """A dataclass from a request's fields: unknown fields are refused by name."""
    if not isinstance(doc, dict):
        raise RTCacheError(f"{cls.__name__}: a map of fields is expected")
    names = {f for f in cls.__dataclass_fields__}
    unknown = sorted(set(doc) - names)
    if unknown:
        raise RTCacheError(f"unknown {cls.__name__} field {unknown[0]!r} (known: {', '.join(sorted(names))})")
    try:
        return cls(**{**doc, **fixed})
    except TypeError as exc:
        raise RTCacheError(f"{cls.__name__}: {one_line(exc, 200)}") from None


class Server:
    """The websocket server over a MemoryService: the event loop decodes, computes and replies, a
    poller thread follows the lake; HTTP GETs on the same port for health."""

    def __init__(self, service: MemoryService, token: Optional[str] = None):
        self.service, self.token = service, token
        self.stopping = threading.Event()
        self.ready = False

    def _authorized(self, headers) -> bool:
        if not self.token:
            return True
        given = headers.get("Authorization", "")
        return hmac.compare_digest(given.encode(), f"Bearer {self.token}".encode())

    def process_request(self, connection, request):
        """HTTP on the websocket's port: health, readiness, info; the token before any upgrade."""
        path = request.path.split("?", 1)[0]
        if path == "/healthz":  # liveness and readiness say nothing of the memory: no token needed
            return connection.respond(http.HTTPStatus.OK, "ok\n")
        if path == "/readyz":
            return connection.respond(
                http.HTTPStatus.OK if self.ready else http.HTTPStatus.SERVICE_UNAVAILABLE,
                "ready\n" if self.ready else "starting\n",
            )
        if not self._authorized(request.headers):
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "a valid Authorization: Bearer token is required\n")
        if path == "/info":
            response = connection.respond(http.HTTPStatus.OK, json.dumps(self.service.info(), default=str) + "\n")
            response.headers["Content-Type"] = "application/json"
            return response
        return None  # the websocket upgrade

    async def handle(self, ws) -> None:
        async for data in ws:
            started = time.perf_counter()
            req: dict = {}
            try:
                req = unpack(data)
                op = req.get("op")
                if op == "health":
                    reply = {"ok": True, "version": self.service.current.memory.version.id}
                elif op == "info":
                    reply = {"ok": True, **self.service.info()}
                elif op in ("search", "decide"):
                    fn: Callable[[dict], dict] = getattr(self.service, op)
                    result = fn(req)
                    reply = {"ok": True, **result}
                    self.service.record(op, (time.perf_counter() - started) * 1e3, result)
                else:
                    raise RTCacheError(f"unknown op {op!r} (search, decide, health, info)")
            except RTCacheError as exc:
                reply = {"ok": False, "error": one_line(exc)}
            except Exception as exc:  # a bug answers one line and the server keeps serving
                print(f"rtcache serve: internal error: {type(exc).__name__}: {one_line(exc)}", file=sys.stderr, flush=True)
                reply = {"ok": False, "error": f"internal error: {type(exc).__name__}: {one_line(exc, 300)}"}
            reply["id"] = req.get("id") if isinstance(req, dict) else None
            reply["server_ms"] = round((time.perf_counter() - started) * 1e3, 3)
            if self.service.reload_error:
                reply["reload_error"] = self.service.reload_error
            await ws.send(pack(reply))

    def _poll(self, every_s: float) -> None:
        while not self.stopping.wait(every_s):
            try:
                if self.service.refresh():
                    print(f"rtcache serve: now serving {self.service.current.memory.version.id}", file=sys.stderr, flush=True)
            except Exception as exc:  # the poller must outlive a bad moment of the lake
                self.service.reload_error = f"{type(exc).__name__}: {one_line(exc, 300)}"

    async def run(self, host: str, port: int, on_ready: Optional[Callable[[int], None]] = None) -> None:
        from websockets.asyncio.server import serve

        poller = threading.Thread(target=self._poll, args=(float(os.environ.get(POLL_ENV, "0.25")),), daemon=True)
        poller.start()
        stop = asyncio.get_running_loop().create_future()
        if threading.current_thread() is threading.main_thread():  # `rtcache serve`; a test may run it in a thread
            for sig in (signal.SIGTERM, signal.SIGINT):
                asyncio.get_running_loop().add_signal_handler(sig, lambda: stop.done() or stop.set_result(None))
        async with serve(
            self.handle, host, port, max_size=MAX_MESSAGE_BYTES, process_request=self.process_request, compression=None
        ) as server:
            bound = server.sockets[0].getsockname()[1]
            self.ready = True
            if on_ready:
                on_ready(bound)
            await stop
        self.stopping.set()


def serve_root(
    root: str,
    host: str = "127.0.0.1",
    port: int = 8765,
    encoder_name: Optional[str] = None,
    model_dir: Optional[str] = None,
    device: str = "auto",
    load_model: bool = True,
    default_mode: Optional[str] = None,
    cold_wait_ms: Optional[float] = None,
) -> None:
    """Open ROOT's memory and the encoder (none with `load_model` False: vector queries only), then
    serve until SIGTERM or Ctrl-C."""
    from catalog.settings import model_dir_for
    from catalog.versions import get_version
    from schemas.defaults import MODES
    from schemas.errors import check_choice
    from transforms.encoders import load_encoder, resolve_encoder

    if default_mode is not None:
        check_choice("--mode", default_mode, MODES)
    if cold_wait_ms is not None and not cold_wait_ms >= 0:
        raise RTCacheError(f"--cold-wait-ms must be a number of ms >= 0 (got {cold_wait_ms})")
    token = os.environ.get(TOKEN_ENV) or None
    if not is_loopback(host) and not token:
        raise RTCacheError(f"--host {host}: serving beyond this machine needs ${TOKEN_ENV} (a shared secret every client sends)")
    version = get_version(root)
    name = encoder_name or (next(iter(version.artifacts.embeddings)) if len(version.artifacts.embeddings) == 1 else None)
    if name is None:
        from schemas.defaults import DEFAULT_ENCODER

        name = DEFAULT_ENCODER
    if load_model:
        info = resolve_encoder(name, model_dir_for(root, model_dir))
        service = MemoryService(root, name, load_encoder(info, device), info.weights_hash, info.part_dirs, cold_wait_ms)
    else:  # the robot embeds its frames itself and sends vectors
        weights = version.artifacts.embeddings[name].weights_hash if name in version.artifacts.embeddings else ""
        service = MemoryService(root, name, None, weights, cold_wait_ms=cold_wait_ms)
    service.default_mode = default_mode
    server = Server(service, token)

    def ready(bound: int) -> None:
        meta = service.info()
        print(
            f"rtcache serve: {Path(root).resolve()} version {meta['version']} ({meta['frames']} frames, encoder {name}) "
            f"on ws://{host}:{bound} (health http://{host}:{bound}/healthz)",
            file=sys.stderr,
            flush=True,
        )

    from lake.threads import one_blas_thread

    with one_blas_thread():  # retrieval is memory-bound: OpenBLAS's spinning workers only take the cores from torch
        asyncio.run(server.run(host, port, ready))
