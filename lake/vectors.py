"""Vectors stored once: the embeddings Parquet, written so that its vector column can be read in place
as fixed-stride float16 rows, is also the rows the ANN segments rescore and scan (no second copy).

The layout (`LAYOUT`, and the embeddings writers use it): every row group's vector column chunk is
one uncompressed PLAIN data page without a dictionary. Such a page is a header, the list's levels and
then the values, rows x dim float16 back to back, so a row group's rows are the last rows*dim*2
bytes of its column chunk, at offsets the footer gives. `file_runs` checks that a file is laid out so
(the footer's encodings and sizes, and the page header, parsed, saying that one page fills the
chunk) and returns its runs; a file that is not (an older lake's, whose pages are 1 MB) is read the
ordinary way and its segment keeps a copy of its rows. `check_written` reads a just-written file
back through the map and compares every row, so a writer whose layout changed fails loudly.

Why Parquet and not a side .npy: the embeddings file stays one file with one checksum that DuckDB,
pyarrow and every reader of the lake read as before (the schema is unchanged); only the page size
changes. A row group of 16,384 rows (71 MB at 2176-d) is one page that readers decode at once."""

from __future__ import annotations

import contextlib
import json
import mmap
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

VECTOR_COLUMN = "vector"
ROW_GROUP_ROWS = 16384
LAYOUT = {"row_group_size": ROW_GROUP_ROWS, "data_page_size": 1 << 30}  # one page a row group
MAX_HEADER = 1 << 16  # a page header and the levels before the values: far less than this


@dataclass(frozen=True)
class Run:
    """`rows` consecutive float16 rows of `dim`, starting `offset` bytes into the lake file `path`."""

    path: str
    offset: int
    rows: int


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            return value, pos


def _page_sizes(buf: bytes) -> Optional[tuple[int, int]]:
    """(page type, compressed page size) from the first three fields of a Thrift-compact PageHeader
    (three i32 fields with ids 1, 2, 3: type, uncompressed size, compressed size), None otherwise."""
    pos, values = 0, []
    for _ in range(3):
        if pos >= len(buf) or buf[pos] != 0x15:  # field-id delta 1, type i32
            return None
        raw, pos = _varint(buf, pos + 1)
        values.append((raw >> 1) ^ -(raw & 1))  # zigzag
    return values[0], values[2]


def file_runs(path: Path, rel: str) -> Optional[tuple[int, list[tuple[int, Run]]]]:
    """(dim, [(first row, Run) per row group]) when the file's vector column is laid out in place,
    else None."""
    import pyarrow.parquet as pq

    meta = pq.ParquetFile(path).metadata
    names = [meta.schema.column(i).path for i in range(meta.num_columns)]
    col = next((i for i, n in enumerate(names) if n.split(".")[0] == VECTOR_COLUMN), None)
    if col is None or meta.schema.column(col).physical_type != "FIXED_LEN_BYTE_ARRAY":
        return None
    dim, first, out = None, 0, []
    with open(path, "rb") as handle:
        for g in range(meta.num_row_groups):
            rows, chunk = meta.row_group(g).num_rows, meta.row_group(g).column(col)
            if rows == 0:
                continue
            if chunk.compression != "UNCOMPRESSED" or chunk.has_dictionary_page or set(chunk.encodings) - {"PLAIN", "RLE"}:
                return None
            if chunk.num_values % rows or (dim is not None and chunk.num_values // rows != dim):
                return None
            dim = chunk.num_values // rows
            handle.seek(chunk.data_page_offset)
            sizes = _page_sizes(handle.read(64))
            values = rows * dim * 2
            header = chunk.total_compressed_size - (sizes[1] if sizes else 0)
            if sizes is None or sizes[0] != 0 or sizes[1] < values or not 0 < header < MAX_HEADER:
                return None  # not one V1 data page holding the whole chunk
            end = chunk.data_page_offset + chunk.total_compressed_size
            out.append((first, Run(rel, end - values, rows)))
            first += rows
    return (dim or 0), out


class MappedRows:
    """A segment's float16 rows as runs of files mapped read-only: row i is row i - starts[j] of
    part j. Supports what the segment does with an array: len, shape, slices, gathers by row
    number, and np.asarray (a copy)."""

    def __init__(self, parts: Sequence[np.ndarray], dim: int):
        self.parts = list(parts)  # the np.memmap views (lake/ann.py's scan advises their pages)
        self._views = [np.asarray(p) for p in self.parts]  # the same memory as plain arrays: a gather
        # through np.memmap's subclass hooks cost ~1 ms a query over a 474k-row segment's 29 parts
        self.starts = np.cumsum([0] + [len(p) for p in self.parts]).astype(np.int64)
        self.shape = (int(self.starts[-1]), int(dim))
        self.dtype = np.dtype(np.float16)
        self.ndim = 2

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, key):
        if isinstance(key, slice):
            start, stop, step = key.indices(len(self))
            return self[np.arange(start, stop, step)] if step != 1 else self._range(start, stop)
        rows = np.asarray(key, np.int64).reshape(-1)
        order = np.argsort(rows, kind="stable") if np.any(rows[1:] < rows[:-1]) else None
        ranked = rows if order is None else rows[order]
        if len(ranked) and (ranked[0] < 0 or ranked[-1] >= len(self)):
            raise IndexError(f"row {ranked[0] if ranked[0] < 0 else ranked[-1]} out of {len(self)}")
        out = np.empty((len(rows), self.shape[1]), np.float16)
        cuts = np.searchsorted(ranked, self.starts)  # rows cuts[j]:cuts[j + 1] lie in part j
        for j in np.flatnonzero(np.diff(cuts)):
            lo, hi = cuts[j], cuts[j + 1]
            out[lo:hi] = self._views[j][ranked[lo:hi] - self.starts[j]]  # (np.take is 100x slower on a map)
        if order is None:
            return out
        back = np.empty_like(out)
        back[order] = out
        return back

    def _range(self, start: int, stop: int) -> np.ndarray:
        pieces = []
        for j, part in enumerate(self.parts):
            lo, hi = max(start, self.starts[j]), min(stop, self.starts[j + 1])
            if lo < hi:
                pieces.append(part[lo - self.starts[j] : hi - self.starts[j]])
        return np.concatenate(pieces) if pieces else np.zeros((0, self.shape[1]), np.float16)

    def __array__(self, dtype=None, copy=None):
        out = self._range(0, len(self))
        return out if dtype is None else out.astype(dtype)


def map_runs(lake: Path, runs: Sequence[Run], dim: int, random: bool = False):
    """The runs' rows read in place: one array when they are one run, else a MappedRows. `random`
    (a memory larger than RAM, lake/ann.py `random_reads`): the maps are advised MADV_RANDOM."""
    maps: dict[str, np.memmap] = {}
    parts = []
    for run in runs:
        if run.path not in maps:
            maps[run.path] = np.memmap(Path(lake) / run.path, dtype=np.uint8, mode="r")
            if random:
                random_access(maps[run.path])
        view = maps[run.path][run.offset : run.offset + run.rows * dim * 2]
        if len(view) != run.rows * dim * 2:
            raise ValueError(f"{run.path}: shorter than its ANN runs say")
        parts.append(view.view(np.float16).reshape(run.rows, dim))
    return parts[0] if len(parts) == 1 else MappedRows(parts, dim)


def random_access(array) -> None:
    """madvise(MADV_RANDOM) on the file maps behind `array` (a np.memmap, a view of one, or a
    MappedRows): a page fault then reads that page, not the kernel's readahead window around it.
    Rescoring gathers ~300 scattered rows a query; with readahead each fault read the disk's window
    (8 MB on this machine, whose read_ahead_kb is 8192: README "Open-X scale"), and at 10M frames
    (43.5 GB of vectors against 24 GB of RAM) those reads evicted the pages the next query needed:
    the same query answered in 5 ms run twice in a row but in 70-400 ms in the bench's passes."""
    for part in getattr(array, "parts", [array]):
        mm = _file_map(part)
        if mm is not None:
            mm.madvise(mmap.MADV_RANDOM)


def _file_map(array):
    """The mmap object behind a np.memmap (or a view of one) when it can be advised, else None."""
    mm = getattr(array, "_mmap", None)
    return mm if mm is not None and hasattr(mm, "madvise") else None


def prefetch(array, rows) -> int:
    """madvise(MADV_WILLNEED) on the pages of each of `rows` of `array` (a view of a np.memmap, or a
    MappedRows): the kernel queues the reads of the ones not cached at once, and the gather that
    follows waits for them together rather than faulting them in one after another. Measured on this
    disk, 344 rows of a 2 GB embeddings file, evicted: 18-23 ms gathered by faults, 3-6 ms with the
    advice first (its own cost ~2-3 ms of it). On cached pages the calls cost ~2 us a row, so a
    memory issues them only for rows that may be cold (lake/ann.py `Segment._gather`). Returns the
    calls made."""
    rows = np.asarray(rows, np.int64).reshape(-1)
    parts = getattr(array, "parts", None)
    if parts is None:
        return _willneed(array, rows)
    which = np.searchsorted(array.starts, rows, side="right") - 1
    return sum(_willneed(parts[j], rows[which == j] - array.starts[j]) for j in np.unique(which))


def _willneed(part, rows: np.ndarray) -> int:
    mm = _file_map(part)
    if mm is None or len(rows) == 0:
        return 0
    width = int(part.shape[1]) * part.dtype.itemsize
    starts = _offset_in_map(part, mm) + rows * width
    pages = starts // mmap.PAGESIZE * mmap.PAGESIZE
    for lo, end in zip(pages.tolist(), (starts + width).tolist()):
        mm.madvise(mmap.MADV_WILLNEED, lo, end - lo)
    return len(rows)


def file_start(part) -> Optional[tuple[str, int]]:
    """(file path, byte offset of row 0) of `part`, a view of a np.memmap; None when it is not a file
    map (an array in this process). lake/cold.py reads rows at these offsets with pread."""
    mm, path = _file_map(part), getattr(part, "filename", None)
    if mm is None or path is None:
        return None
    return path, _offset_in_map(part, mm) + int(part.offset) // mmap.ALLOCATIONGRANULARITY * mmap.ALLOCATIONGRANULARITY


def _offset_in_map(array, mm) -> int:
    """Where `array`'s first byte lies in the file map `mm` it views."""
    return array.__array_interface__["data"][0] - np.frombuffer(mm, np.uint8).__array_interface__["data"][0]


@contextlib.contextmanager
def sequential(array, random: bool = True):
    """The pages under `array` (a view of a np.memmap) advised MADV_SEQUENTIAL while a scan reads
    them in order (readahead on), then MADV_RANDOM again (`random_access`), or MADV_NORMAL for a map
    that was not advised random (`random` False). Measured at 10M: an exact scan of a map left random
    read ~70 MB/s, page by page."""
    mm = _file_map(array)
    if mm is None or array.size == 0:
        yield
        return
    start = _offset_in_map(array, mm)
    lo = start // mmap.PAGESIZE * mmap.PAGESIZE
    length = min(start + array.nbytes, len(mm)) - lo
    mm.madvise(mmap.MADV_SEQUENTIAL, lo, length)
    try:
        yield
    finally:
        mm.madvise(mmap.MADV_RANDOM if random else mmap.MADV_NORMAL, lo, length)


def runs_json(runs: Sequence[Run], dim: int) -> bytes:
    return json.dumps({"dim": int(dim), "dtype": "float16", "runs": [[r.path, r.offset, r.rows] for r in runs]}).encode()


def read_runs(path: Path) -> tuple[list[Run], int]:
    doc = json.loads(Path(path).read_text())
    return [Run(str(p), int(o), int(n)) for p, o, n in doc["runs"]], int(doc["dim"])


def check_written(path: Path, vectors) -> None:
    """Raise unless the file just written reads back through its runs as `vectors` (an Arrow list
    column): the writers' promise that the lake stores each vector once, readable in place."""
    found = file_runs(Path(path), "")
    flat = vectors.combine_chunks().flatten().to_numpy(zero_copy_only=False) if len(vectors) else np.zeros(0, np.float16)
    if found is None:
        raise RuntimeError(f"{path}: the vector column was not written as one page a row group (pyarrow changed?)")
    dim, runs = found
    expect = np.asarray(flat, np.float16).reshape(len(vectors), -1) if len(vectors) else flat.reshape(0, max(dim, 1))
    got = (
        np.asarray(map_runs(Path(path).parent, [Run(Path(path).name, r.offset, r.rows) for _, r in runs], dim))
        if runs
        else expect[:0]
    )
    if got.shape != expect.shape or not np.array_equal(got.view(np.uint16), expect.view(np.uint16)):
        raise RuntimeError(f"{path}: the vector pages do not read back as the rows written")
