"""Checksums of the lake's files: SHA-256, computed while a file is written (a `HashingFile` the writer
writes through, so a large file is never read back) and recomputed by `rtcache verify --lake`.

Why SHA-256: a strong hash (a flipped bit anywhere changes it, and no one can forge a file to match),
and with the CPU's SHA extensions (OpenSSL uses them; these machines have them) it runs at ~2 GB/s a
core, faster than BLAKE2b in hashlib here. The manifest records `sha256` per file; a file written
before checksums existed has none and is checked by size only (verify says how many)."""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

ALGORITHM = "sha256"
CHUNK = 1 << 20


class HashingFile(io.RawIOBase):
    """A write-only file that hashes every byte it writes (pyarrow, numpy and json write through it);
    `digest` is the hex checksum of what was written, `size` its length."""

    def __init__(self, path: str | Path):
        super().__init__()
        self._out = open(path, "wb")
        self._hash = hashlib.new(ALGORITHM)
        self.size = 0

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        self._hash.update(view)
        self._out.write(view)
        self.size += len(view)
        return len(view)

    def tell(self) -> int:
        return self.size

    def flush(self) -> None:
        if not self._out.closed:
            self._out.flush()

    def close(self) -> None:
        if not self.closed:
            self._out.close()
        super().close()

    @property
    def digest(self) -> str:
        return self._hash.hexdigest()


def file_sha256(path: str | Path) -> str:
    """The checksum of a file on disk, read in 1 MiB chunks."""
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, ALGORITHM).hexdigest()
