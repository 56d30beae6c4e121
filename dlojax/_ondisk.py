"""Arrays on disk read and written a slice of the first axis at a time (``.npy``/``.npz``).

Plain reads and appends rather than ``numpy.memmap``: the pages of a memmap stay counted
in the process's resident memory once touched, so a long recording read or written through
one would grow the process by the size of the file.
"""

from __future__ import annotations

import os
import shutil
import struct
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np


class OnDiskArray:
    """A C-ordered array in a file, read in slices of its first axis without a memmap.

    Plain reads rather than ``numpy.memmap`` keep the resident memory at one slice: the
    pages of a memmap stay counted in the process's memory once touched.
    """

    def __init__(self, path, offset: int, dtype, shape: tuple[int, ...]):
        self.path, self.offset = str(path), int(offset)
        self.dtype, self.shape = np.dtype(dtype), tuple(int(s) for s in shape)
        self.ndim = len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, key):
        if not isinstance(key, slice):
            raise TypeError("OnDiskArray supports slices of the first axis only")
        start, stop, step = key.indices(self.shape[0])
        if step != 1:
            raise TypeError("OnDiskArray supports contiguous slices only")
        stop = max(stop, start)
        row = int(np.prod(self.shape[1:], dtype=np.int64))
        count = (stop - start) * row
        with open(self.path, "rb") as f:
            out = np.fromfile(
                f, self.dtype, count=count, offset=self.offset + start * row * self.dtype.itemsize
            )
        if out.size != count:
            raise ValueError(f"'{self.path}' is truncated")
        return out.reshape((stop - start,) + self.shape[1:])

    def __array__(self, dtype=None, copy=None):
        if self.ndim == 0:
            a = np.fromfile(self.path, self.dtype, count=1, offset=self.offset).reshape(())
        else:
            a = self[:]
        return a if dtype is None else a.astype(dtype)


def _npy_header(f):
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    else:
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    return shape, fortran, dtype


def open_npy(path):
    with open(path, "rb") as f:
        shape, fortran, dtype = _npy_header(f)
        offset = f.tell()
    if fortran or dtype.hasobject:
        return np.load(path, allow_pickle=False)
    return OnDiskArray(path, offset, dtype, shape)


def npz_member(path, key):
    """The member ``key`` of an ``.npz``: on disk if stored uncompressed, else loaded."""
    with zipfile.ZipFile(path) as zf:
        names = [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
        if key not in names:
            return None, names
        info = zf.getinfo(key + ".npy")
    if info.compress_type == zipfile.ZIP_STORED:
        with open(path, "rb") as f:
            f.seek(info.header_offset)
            local = f.read(30)
            name_len, extra_len = struct.unpack("<HH", local[26:30])
            f.seek(info.header_offset + 30 + name_len + extra_len)
            shape, fortran, dtype = _npy_header(f)
            offset = f.tell()
        if not fortran and not dtype.hasobject:
            return OnDiskArray(path, offset, dtype, shape), names
    with np.load(path, allow_pickle=False) as z:
        return z[key], names



class NpzStreamWriter:
    """Appends arrays chunk by chunk along their first axis, then zips them as ``.npz``.

    Each key goes to its own ``.npy`` file next to the output (header first, then raw
    chunks in order); ``close`` stores them uncompressed in the zip, streamed from disk,
    so that neither writing nor zipping holds more than a chunk in memory, and the result
    can be read back a slice at a time by :func:`read_points`-style readers.
    """

    def __init__(self, path, fields: dict[str, tuple[tuple[int, ...], Any]], extras=None):
        self.path = Path(path)
        self.fields = {k: (tuple(s), np.dtype(d)) for k, (s, d) in fields.items()}
        self.extras = dict(extras or {})
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=self.path.parent))
        self.files, self.written = {}, 0
        for k, (shape, dtype) in self.fields.items():
            f = open(self.tmp / f"{k}.npy", "wb")
            np.lib.format.write_array_header_2_0(
                f, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                    "shape": shape}
            )
            self.files[k] = f

    def write(self, arrays: dict[str, np.ndarray]) -> None:
        k0 = None
        for k, (shape, dtype) in self.fields.items():
            a = np.ascontiguousarray(arrays[k], dtype=dtype)
            if a.shape[1:] != shape[1:] or (k0 is not None and a.shape[0] != k0):
                raise ValueError(f"chunk of '{k}' has shape {a.shape}, expected (K,) + {shape[1:]}")
            k0 = a.shape[0]
            self.files[k].write(a.tobytes())
        self.written += k0 or 0

    def close(self) -> None:
        for f in self.files.values():
            f.close()
        for k, (shape, _) in self.fields.items():
            if self.written != shape[0]:
                self.abort()
                raise ValueError(f"wrote {self.written} frames of '{k}', expected {shape[0]}")
        partial = self.tmp / "out.npz"
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for k in self.fields:
                zf.write(self.tmp / f"{k}.npy", arcname=f"{k}.npy")
            for k, v in self.extras.items():
                with zf.open(f"{k}.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.asarray(v), allow_pickle=False)
        os.replace(partial, self.path)
        shutil.rmtree(self.tmp, ignore_errors=True)

    def abort(self) -> None:
        for f in self.files.values():
            f.close()
        shutil.rmtree(self.tmp, ignore_errors=True)


