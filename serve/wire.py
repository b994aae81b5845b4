"""The wire format: msgpack with numpy arrays as an extension type (dtype, shape, raw bytes), as
openpi's msgpack-numpy does for robot policies; one request and one response per websocket message.

Bounds a request cannot pass (the server refuses it with a one-line error and keeps serving):
MAX_MESSAGE_BYTES (a raw 4K RGB frame, 3840 x 2160 x 3 bytes, plus 1 MiB), MAX_IMAGE_PIXELS for
an image sent encoded (JPEG/PNG), arrays of the plain numeric dtypes only (no object arrays, which
could carry pickles)."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from schemas.errors import RTCacheError

MAX_IMAGE_PIXELS = 3840 * 2160  # a 4K frame
MAX_MESSAGE_BYTES = MAX_IMAGE_PIXELS * 3 + (1 << 20)
_NDARRAY = 1  # msgpack extension code
_DTYPES = {"uint8", "int32", "int64", "float16", "float32", "float64", "bool"}


def _default(obj: Any):
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in _DTYPES:
            raise TypeError(f"arrays of dtype {obj.dtype} do not travel")
        head = msgpack.packb([obj.dtype.name, list(obj.shape)])
        return msgpack.ExtType(_NDARRAY, head + np.ascontiguousarray(obj).tobytes())
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} does not travel")


def _ext_hook(code: int, data: bytes):
    if code != _NDARRAY:
        raise RTCacheError(f"unknown msgpack extension {code}")
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=len(data))
    unpacker.feed(data)
    dtype, shape = next(unpacker)
    if dtype not in _DTYPES or not isinstance(shape, list) or len(shape) > 4:
        raise RTCacheError(f"an array of dtype {dtype!r} and shape {shape!r} is not accepted")
    body = data[unpacker.tell() :]
    count = int(np.prod(shape)) if shape else 1
    if count * np.dtype(dtype).itemsize != len(body):
        raise RTCacheError(f"an array's bytes ({len(body)}) do not match its shape {shape} and dtype {dtype}")
    return np.frombuffer(body, dtype=dtype).reshape(shape)


def pack(message: dict) -> bytes:
    return msgpack.packb(message, default=_default, use_bin_type=True)


def unpack(data: bytes) -> dict:
    """A message as a dict; anything else (or malformed bytes) is a one-line RTCacheError."""
    if not isinstance(data, (bytes, bytearray)):
        raise RTCacheError("messages are binary msgpack, not text")
    try:
        message = msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=True, max_bin_len=MAX_MESSAGE_BYTES)
    except RTCacheError:
        raise
    except Exception as exc:  # any decoding error is the message's
        raise RTCacheError(f"not a msgpack message: {type(exc).__name__}: {str(exc)[:120]}") from None
    if not isinstance(message, dict):
        raise RTCacheError("a message is a msgpack map")
    return message
