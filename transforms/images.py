"""Frame bytes for the lake: JPEG passes through untouched; anything else (PNG, BGR) is re-encoded."""

from __future__ import annotations

import io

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


def lake_jpeg(data: bytes, bgr: bool = False) -> tuple[bytes, int, int]:
    """(jpeg bytes, height, width) for one stored image.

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
            return bytes(data), height, width
        img = _decode(data)
        if bgr:
            r, g, b = img.split()
            img = Image.merge("RGB", (b, g, r))
        return encode_jpeg(img), img.height, img.width
    except EpisodeError:
        raise
    except Exception as exc:
        raise EpisodeError(f"undecodable image: {type(exc).__name__}: {exc}".splitlines()[0][:200]) from None
