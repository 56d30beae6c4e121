"""Arrays on disk read and written a slice of the first axis at a time (``.npy``/``.npz``).

Plain reads and appends rather than ``numpy.memmap``: the pages of a memmap stay counted
in the process's resident memory once touched, so a long recording read or written through
one would grow the process by the size of the file.
"""

from __future__ import annotations

import math
import os
import shutil
import struct
import tempfile
import tokenize
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

OBJECTS = "it holds Python objects, not arrays of numbers"
"""What a reader says of an ``.npy`` holding an object array (dlojax never unpickles)."""

ZIP_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError,
              struct.error)
"""What :mod:`zipfile` raises on a damaged archive besides ValueError and OSError: a bad
CRC or directory, a broken deflate stream, an unknown compression method or an encrypted
member, a local header cut short."""


def looks_like(path) -> str | None:
    """What the first bytes of a file say it is, for a message about a file under the
    wrong extension: ``"an .npz (zip) file"``, ``"an .npy file"``, ``"a C3D file"``,
    ``"UTF-16 text"``, ``"a text (CSV) file"``, ``"empty"``, ``"the first bytes of an .npz
    file"`` (or ``.npy``: a file cut after them), or None (binary, unknown)."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return None
    if not head:
        return "empty"
    if head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06"):
        return "an .npz (zip) file"
    if head.startswith(b"\x93NUMPY"):
        return "an .npy file"
    if len(head) < 6 and (b"PK\x03\x04".startswith(head) or b"\x93NUMPY".startswith(head)):
        return "the first bytes of an " + (".npz" if head[:1] == b"P" else ".npy") + " file"
    if len(head) >= 2 and head[1] == 0x50 and 0 < head[0] < 32:  # parameter block, 0x50
        return "a C3D file"
    if head.startswith((b"\xff\xfe", b"\xfe\xff")):
        return "UTF-16 text"
    # text in any 8-bit encoding: no NUL, hardly a control character besides \t \n \r \f \v
    control = sum(head.count(bytes([c])) for c in range(32) if c not in range(9, 14))
    if b"\x00" not in head and control <= len(head) // 100:
        return "a text (CSV) file"
    return None


def _not_a(what: str, path) -> str:
    """``"it is not WHAT"``, with what the file looks like where that is known."""
    seen = looks_like(path)
    return f"it is not {what}" + ("" if seen is None else
                                  " (it is empty)" if seen == "empty" else
                                  f" (it looks like {seen})")


def _not_zip(path) -> str:
    if looks_like(path) in ("an .npz (zip) file", "the first bytes of an .npz file"):
        # starts as one, lacks the directory at its end
        return "it is truncated or damaged (the zip directory at its end is missing)"
    return _not_a("a zip archive, as an .npz is", path)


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
    """``(shape, fortran, dtype)`` of the ``.npy`` stream ``f``, read from its start.

    Raises:
        ValueError: no ``.npy`` header there, or a damaged one (whatever numpy's parser
            raised on it, said in one line).
    """
    try:
        with warnings.catch_warnings():
            # numpy warns where it had to clean a header up (Python 2 files): not for a user
            warnings.simplefilter("ignore")
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unknown .npy format version {version[0]}.{version[1]}")
    except ValueError as e:
        text = str(e)
        if text.startswith("EOF"):
            raise ValueError("it is truncated inside its array header") from None
        if "magic string" in text:
            raise ValueError("it does not start as an .npy array does") from None
        raise ValueError("its array header is damaged") from None
    except (SyntaxError, tokenize.TokenError, TypeError, OverflowError, RecursionError):
        # numpy's header parser lets these through on some damaged headers
        raise ValueError("its array header is damaged") from None
    if any(isinstance(n, bool) or n < 0 for n in shape):
        raise ValueError(f"its array header gives the shape {shape}")
    return shape, fortran, dtype


def _member_header(f, key):
    """:func:`_npy_header` of the member ``key`` of an ``.npz``, its errors naming it."""
    try:
        return _npy_header(f)
    except ValueError as e:
        raise ValueError(f"its array '{key}': {e}") from None


def _check_size(shape, dtype, have: int, what: str = "it") -> None:
    """A ValueError where ``have`` bytes of data are not what the header announces: fewer
    (truncated), or more (a header damaged into a smaller shape would read part of the
    data as the whole)."""
    need = math.prod(shape) * dtype.itemsize
    if have != need:
        raise ValueError(
            f"{what} is {'truncated' if have < need else 'damaged'} (its header announces "
            f"shape {tuple(shape)} of {dtype}, {need} bytes of data, and {max(have, 0)} "
            "bytes follow)"
        )


def open_npy(path):
    """The array of an ``.npy`` file, on disk (an :class:`OnDiskArray`) where it is C-ordered.

    Raises:
        ValueError: not an ``.npy`` file, a damaged header, fewer bytes of data than the
            header announces, or an array of Python objects.
    """
    with open(path, "rb") as f:
        if f.read(6) != b"\x93NUMPY":
            if looks_like(path) == "the first bytes of an .npy file":
                raise ValueError("it is truncated inside its array header")
            raise ValueError(_not_a("an .npy array", path))
        f.seek(0)
        shape, fortran, dtype = _npy_header(f)
        offset = f.tell()
    if dtype.hasobject:
        raise ValueError(OBJECTS)
    _check_size(shape, dtype, os.path.getsize(path) - offset)
    if fortran:
        return np.load(path, allow_pickle=False)
    return OnDiskArray(path, offset, dtype, shape)


def _stored_crc(path, start: int, size: int) -> int:
    """CRC-32 of ``size`` bytes of ``path`` from ``start``, read a MiB at a time."""
    crc = 0
    with open(path, "rb") as f:
        f.seek(start)
        while size > 0:
            block = f.read(min(size, 2**20))
            if not block:
                break
            crc = zlib.crc32(block, crc)
            size -= len(block)
    return crc


def _check_member(zf, info, key) -> None:
    """Refuses a zipped member ``key`` whose .npy header is damaged, holds Python objects,
    or announces more or fewer bytes than the member has."""
    with zf.open(info) as f:
        shape, _, dtype = _member_header(f, key)
        at = f.tell()
    if dtype.hasobject:
        raise ValueError(f"its array '{key}': {OBJECTS}")
    _check_size(shape, dtype, info.file_size - at, f"its array '{key}'")


def npz_member(path, key):
    """The member ``key`` of an ``.npz``: on disk if stored uncompressed, else loaded.

    Returns ``(array or None, names of the members)``.

    Raises:
        ValueError: not a zip archive, a damaged one (the member's CRC-32 is checked, so
            that damaged data are not read as numbers), a member with fewer bytes than its
            header announces, or an array of Python objects.
    """
    if not zipfile.is_zipfile(path):
        raise ValueError(_not_zip(path))
    try:
        with zipfile.ZipFile(path) as zf:
            names = [n[:-4] for n in zf.namelist() if n.endswith(".npy")]
            if key not in names:
                return None, names
            info = zf.getinfo(key + ".npy")
            if info.compress_type != zipfile.ZIP_STORED:
                _check_member(zf, info, key)
                with np.load(path, allow_pickle=False) as z:
                    return z[key], names
        with open(path, "rb") as f:
            f.seek(info.header_offset)
            local = f.read(30)
            if len(local) < 30 or local[:4] != b"PK\x03\x04":
                raise ValueError(f"its array '{key}' has a damaged zip header")
            name_len, extra_len = struct.unpack("<HH", local[26:30])
            start = info.header_offset + 30 + name_len + extra_len
            f.seek(start)
            shape, fortran, dtype = _member_header(f, key)
            offset = f.tell()
        if dtype.hasobject:
            raise ValueError(f"its array '{key}': {OBJECTS}")
        end = min(start + info.file_size, os.path.getsize(path))
        _check_size(shape, dtype, end - offset, f"its array '{key}'")
        if _stored_crc(path, start, info.file_size) != info.CRC:
            raise ValueError(f"its array '{key}' is damaged (its CRC-32 does not match)")
    except ZIP_ERRORS as e:
        raise ValueError(_zip_damage(e)) from None
    if not fortran:
        return OnDiskArray(path, offset, dtype, shape), names
    with np.load(path, allow_pickle=False) as z:
        return z[key], names


def _zip_damage(e: BaseException) -> str:
    return f"it is a damaged zip archive ({' '.join(str(e).split()) or type(e).__name__})"


def load_npz(path) -> dict[str, np.ndarray]:
    """Every array of an ``.npz``, loaded; a ValueError (the file not named) where it is
    not a readable one: not a zip archive, damaged, or holding Python objects."""
    if not zipfile.is_zipfile(path):
        raise ValueError(_not_zip(path))
    out = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                _check_member(zf, info, info.filename[:-4])
        with np.load(path, allow_pickle=False) as z:
            for k in z.files:
                out[k] = z[k]
    except ZIP_ERRORS as e:
        raise ValueError(_zip_damage(e)) from None
    return out


class NpzStreamWriter:
    """Appends arrays chunk by chunk along their first axis, then zips them as ``.npz``.

    Each key goes to its own ``.npy`` file in a work folder next to the output (header
    first, then raw chunks in order); ``close`` stores them uncompressed in the zip,
    streamed from disk, so that neither writing nor zipping holds more than a chunk in
    memory, and the result can be read back a slice at a time by :func:`read_points`-style
    readers.

    Args:
        path: the ``.npz`` to write.
        fields: key -> (shape of the whole array, dtype).
        extras: small arrays stored whole.
        workdir: the work folder (default: a fresh temporary one). A fixed one, with
            ``resume_from`` = K, continues a run that wrote K frames there: each field's
            file is cut back to its first K frames and appended to from there.
    """

    def __init__(self, path, fields: dict[str, tuple[tuple[int, ...], Any]], extras=None,
                 workdir=None, resume_from: int = 0):
        self.path = Path(path)
        self.fields = {k: (tuple(s), np.dtype(d)) for k, (s, d) in fields.items()}
        self.extras = dict(extras or {})
        if workdir is None:
            self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=self.path.parent))
        else:
            self.tmp = Path(workdir)
            self.tmp.mkdir(exist_ok=True)
        self.files, self.written = {}, int(resume_from)
        for k, (shape, dtype) in self.fields.items():
            name = self.tmp / f"{k}.npy"
            if resume_from:
                f = open(name, "r+b")
                _npy_header(f)
                row = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
                f.truncate(f.tell() + self.written * row)
                f.seek(0, os.SEEK_END)
            else:
                f = open(name, "wb")
                np.lib.format.write_array_header_2_0(
                    f, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                        "shape": shape}
                )
            self.files[k] = f

    def flush(self) -> None:
        """Hands what was written to the operating system (it survives the process)."""
        for f in self.files.values():
            f.flush()

    def read(self, key: str, start: int, stop: int) -> np.ndarray:
        """Rows ``start:stop`` of ``key`` as written so far (after :meth:`flush`)."""
        shape, dtype = self.fields[key]
        with open(self.tmp / f"{key}.npy", "rb") as f:
            _npy_header(f)
            offset = f.tell()
        return OnDiskArray(self.tmp / f"{key}.npy", offset, dtype, shape)[start:stop]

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


