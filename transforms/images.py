"""Frame bytes for the lake: JPEG passes through untouched; anything else (PNG, BGR) is re-encoded."""

from __future__ import annotations

import io
from dataclasses import dataclass

from schemas.errors import EpisodeError

JPEG_QUALITY = 95
_JPEG_SOI = b"\xff\xd8\xff"
_JPEG_EOI = b"\xff\xd9"


def _decode(data: bytes):
    from PIL import Image

    img = Image.open(io.BytesIO(data))
    img.load()
    return img.convert("RGB")


def decode_rgb(data: bytes):
    """Stored frame bytes -> uint8 HxWx3. JPEG in YCbCr or greyscale goes through simplejpeg
    (libjpeg-turbo straight into a numpy array: ~2.5x faster than PIL on 128 px frames, the same
    pixels bit for bit, strict about truncated data); anything else, and anything simplejpeg
    refuses, goes through PIL, whose error is the one a bad frame reports."""
    import numpy as np

    if data[:3] == _JPEG_SOI:
        import simplejpeg

        try:
            if simplejpeg.decode_jpeg_header(data)[2] in ("YCbCr", "Gray"):
                return simplejpeg.decode_jpeg(data, colorspace="RGB", strict=True)
        except ValueError:
            pass  # let PIL decode it or say why not
    return np.asarray(_decode(data))


def encode_jpeg(rgb, quality: int = JPEG_QUALITY) -> bytes:
    """uint8 HxWx3 array or PIL image -> JPEG bytes."""
    from PIL import Image

    img = rgb if isinstance(rgb, Image.Image) else Image.fromarray(rgb)
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


CONSTANT_TOLERANCE = 2  # grey levels: a placeholder frame is one colour, up to JPEG rounding
# A JPEG of one colour costs under ~0.05 bytes a pixel (every block is a DC value and an end of
# block); real frames cost ten times that. Only JPEGs under this size are decoded to check.
_CONSTANT_JPEG_BYTES_PER_PIXEL = 0.25
_JPEG_HEADER_BYTES = 2048


def is_constant(rgb) -> bool:
    """Whether an image is one colour (what RLDS stores for a camera an episode lacks)."""
    import numpy as np

    arr = np.asarray(rgb)
    return arr.size == 0 or int(arr.max()) - int(arr.min()) <= CONSTANT_TOLERANCE


def _jpeg_is_constant(data: bytes, height: int, width: int) -> bool:
    """A constant-colour check that decodes only small JPEGs, at 1/8 scale (the DCT's DC terms:
    exactly the block means)."""
    if len(data) > _JPEG_HEADER_BYTES + _CONSTANT_JPEG_BYTES_PER_PIXEL * height * width:
        return False
    import simplejpeg

    try:
        return is_constant(simplejpeg.decode_jpeg(data, colorspace="RGB", min_height=1, min_width=1))
    except ValueError:
        return False  # a JPEG simplejpeg refuses is not judged here; the embedder reports it


@dataclass(frozen=True)
class LakeFrame:
    jpeg: bytes
    height: int
    width: int
    constant: bool  # one colour: a placeholder, stored with dummy = true


def lake_jpeg(data: bytes, bgr: bool = False) -> LakeFrame:
    """One stored image as the lake keeps it.

    A JPEG source is checked (start and end markers, a readable header) and kept byte for byte; a
    full decode is left to the embedder, which quarantines what fails then."""
    from PIL import Image

    if not isinstance(data, (bytes, bytearray)) or len(data) == 0:
        raise EpisodeError("empty image")
    try:
        if data.startswith(_JPEG_SOI) and not bgr:
            if not data.rstrip(b"\x00").endswith(_JPEG_EOI):
                raise EpisodeError("truncated JPEG (no end-of-image marker)")
            with Image.open(io.BytesIO(data)) as img:
                width, height = img.size
            return LakeFrame(bytes(data), height, width, _jpeg_is_constant(bytes(data), height, width))
        img = _decode(data)
        if bgr:
            r, g, b = img.split()
            img = Image.merge("RGB", (b, g, r))
        return LakeFrame(encode_jpeg(img), img.height, img.width, is_constant(img))
    except EpisodeError:
        raise
    except Exception as exc:
        raise EpisodeError(f"undecodable image: {type(exc).__name__}: {exc}".splitlines()[0][:200]) from None
