"""Checksums of stored arrays: what a writer records and every reader verifies.

A zarr array with a missing chunk file reads as the fill value (zeros) without an error, and
an edited ``zarr.json`` can truncate or reshape an array. So a writer records, per array, its
shape, dtype, chunk count and the SHA-256 of its C-contiguous bytes (in the group's
attributes); a reader compares the stored metadata with the record before reading (no
allocation from an edited shape), checks that every chunk file is present, reads, and compares
the checksum. Any difference is a :class:`~mpa.errors.FormatError` naming the store and array.

Records are plain JSON: ``{"shape": [...], "dtype": "<f4", "chunks": 3, "sha256": "..."}``.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from mpa.errors import FormatError

ALGORITHM = "sha256"
MAX_ARRAY_BYTES = int(os.environ.get("MPA_MAX_ARRAY_BYTES", 1 << 36))  # 64 GiB: a bound before any read
_KEYS = ("shape", "dtype", ALGORITHM)


def digest(arr: np.ndarray) -> str:
    """SHA-256 (hex) of the array's C-contiguous bytes."""
    return hashlib.sha256(_bytes(arr)).hexdigest()


def _bytes(arr: np.ndarray) -> np.ndarray:
    """The C-contiguous bytes of ``arr`` as a flat uint8 view (no copy when already C-ordered)."""
    return np.ascontiguousarray(arr).reshape(-1).view(np.uint8)


class StreamDigest:
    """The record of an array built by appending batches along its first axis (its bytes are
    the concatenation of the batches' bytes, so the checksum equals that of the whole)."""

    def __init__(self) -> None:
        self._h = hashlib.sha256()
        self.rows = 0
        self.tail: tuple[int, ...] | None = None
        self.dtype: np.dtype | None = None

    def update(self, batch: np.ndarray) -> None:
        batch = np.ascontiguousarray(batch)
        if self.tail is None:
            self.tail, self.dtype = batch.shape[1:], batch.dtype
        elif batch.shape[1:] != self.tail or batch.dtype != self.dtype:
            raise ValueError(f"batch {batch.shape} {batch.dtype} does not extend {self.tail} {self.dtype}")
        self._h.update(_bytes(batch))
        self.rows += len(batch)

    def record(self, chunks: int | None = None) -> dict:
        if self.tail is None or self.dtype is None:
            raise ValueError("no batch was added")
        out = {"shape": [self.rows, *self.tail], "dtype": self.dtype.str, ALGORITHM: self._h.hexdigest()}
        if chunks is not None:
            out["chunks"] = int(chunks)
        return out


def describe(arr: np.ndarray, chunks: int | None = None) -> dict:
    """The record of ``arr`` (``chunks``: the number of chunk files it is stored in)."""
    arr = np.asarray(arr)
    out = {"shape": [int(n) for n in arr.shape], "dtype": arr.dtype.str, ALGORITHM: digest(arr)}
    if chunks is not None:
        out["chunks"] = int(chunks)
    return out


def check_record(record: object, path: object, name: str) -> dict:
    """``record`` if it is a well-formed array record; a FormatError otherwise."""
    field = f"arrays.{name}"
    if not isinstance(record, dict) or any(k not in record for k in _KEYS):
        raise FormatError(path, field, f"damaged checksum record (expected an object with {', '.join(_KEYS)})")
    shape, dtype, sha = record["shape"], record["dtype"], record[ALGORITHM]
    if not isinstance(shape, list) or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise FormatError(path, field + ".shape", f"expected a list of non-negative integers, got {shape!r}")
    try:
        dt = np.dtype(dtype) if isinstance(dtype, str) else None
    except TypeError:
        dt = None
    if dt is None or dt.hasobject:
        raise FormatError(path, field + ".dtype", f"not a numeric dtype: {dtype!r}")
    if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        raise FormatError(path, field + "." + ALGORITHM, "expected 64 hex digits")
    chunks = record.get("chunks")
    if chunks is not None and (not isinstance(chunks, int) or isinstance(chunks, bool) or chunks < 0):
        raise FormatError(path, field + ".chunks", f"expected a non-negative integer, got {chunks!r}")
    if int(np.prod(shape, dtype=np.float64)) * dt.itemsize > MAX_ARRAY_BYTES:
        raise FormatError(path, field + ".shape", f"{shape} of {dt} exceeds the {MAX_ARRAY_BYTES} byte limit")
    return record


def verify(arr: np.ndarray, record: dict, path: object, name: str) -> np.ndarray:
    """``arr`` if its shape, dtype and checksum match ``record``; a FormatError otherwise."""
    check_record(record, path, name)
    if list(arr.shape) != record["shape"]:
        raise FormatError(path, name, f"shape {list(arr.shape)} differs from the recorded {record['shape']}")
    if arr.dtype.str != np.dtype(record["dtype"]).str:
        raise FormatError(path, name, f"dtype {arr.dtype.str} differs from the recorded {record['dtype']}")
    if digest(arr) != record[ALGORITHM]:
        raise FormatError(path, name, "checksum differs from the recorded one: the data is damaged or was changed")
    return arr


# --- zarr stores ---------------------------------------------------------------------------

ZARR_CONFIG = {"write_empty_chunks": True}  # every chunk has a file, so a missing one is detectable


def write_zarr_array(group, name: str, data: np.ndarray, chunk_rows: int) -> dict:
    """Store ``data`` as ``group[name]`` (chunks of ``chunk_rows`` along the first axis, every
    chunk written) and return its record."""
    data = np.ascontiguousarray(data)
    chunks = (max(1, min(chunk_rows, len(data))), *data.shape[1:]) if data.ndim else ()
    arr = group.create_array(name, data=data, chunks=chunks, config=ZARR_CONFIG)
    return describe(data, chunks=arr.nchunks)


def read_zarr_array(group, name: str, record: object, path: str | Path) -> np.ndarray:
    """``group[name]`` as a numpy array, verified against ``record`` (see the module doc).

    ``path``: the store (shard or dataset folder) named in errors."""
    record = check_record(record, path, name)
    try:
        arr = group[name]
    except KeyError as exc:
        raise FormatError(path, name, "array missing from the store") from exc
    if not hasattr(arr, "nchunks"):
        raise FormatError(path, name, "expected an array, found a group")
    shape = [int(n) for n in arr.shape]
    if shape != record["shape"]:
        raise FormatError(
            path, name, f"shape {shape} differs from the recorded {record['shape']} (truncated or reshaped)"
        )
    if np.dtype(arr.dtype).str != np.dtype(record["dtype"]).str:
        raise FormatError(path, name, f"dtype {np.dtype(arr.dtype).str} differs from the recorded {record['dtype']}")
    expected = record.get("chunks")
    if expected is not None:
        if arr.nchunks != expected:
            raise FormatError(path, name, f"{arr.nchunks} chunks differ from the recorded {expected}")
        present = arr.nchunks_initialized
        if present != expected:
            raise FormatError(
                path, name, f"{expected - present} of {expected} chunk files are missing (they would read as zeros)"
            )
    try:
        data = np.asarray(arr[...])
    except Exception as exc:  # a damaged chunk (bad compression, wrong size)
        raise FormatError(path, name, f"unreadable chunk ({type(exc).__name__}: {exc})") from exc
    return verify(data, record, path, name)
