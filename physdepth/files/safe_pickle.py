"""Reading pickled numpy object arrays without running code from the file.

Monodepth2's ``gt_depths.npz`` stores ragged depth maps as an object array, which numpy can only
read with ``allow_pickle=True`` — and a pickle can call any function while it loads. Here the
pickle stream is read by an Unpickler that resolves only the globals numpy needs to rebuild
arrays (``_reconstruct``, ``ndarray``, ``dtype``, ``scalar``); any other global (``os.system``,
``builtins.eval``, a class with a ``__reduce__`` payload, ...) is refused before it is called.
"""
from __future__ import annotations

import io
import math
import pickle
import tokenize
import zipfile
import zlib
from pathlib import Path
from typing import IO

import numpy as np

from physdepth.config import excerpt
from physdepth.errors import DataError

# (module, name) pairs a numpy array pickle may reference; numpy 2 renamed numpy.core → numpy._core.
ALLOWED_GLOBALS = frozenset({
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
})


# What reading a corrupt .npy member can raise besides OSError: numpy's header parser
# (ValueError, SyntaxError, tokenize.TokenError), zipfile's decompression (zlib.error, EOFError,
# BadZipFile; NotImplementedError for an unknown compression method, RuntimeError for an encrypted
# member) and a broken pickle (UnpicklingError, and whatever a constructor given wrong arguments
# raises: TypeError, AttributeError, KeyError, IndexError).
NPY_ERRORS: tuple[type[BaseException], ...] = (
    ValueError, SyntaxError, tokenize.TokenError, zlib.error, EOFError, zipfile.BadZipFile, NotImplementedError,
    RuntimeError, pickle.UnpicklingError, TypeError, AttributeError, KeyError, IndexError, MemoryError,
    OverflowError)


class UnsafePickleError(DataError):
    """A pickle stream references a global outside the numpy allow-list."""


class NumpyOnlyUnpickler(pickle.Unpickler):
    """An Unpickler that can rebuild numpy arrays (object arrays included) and nothing else."""

    def find_class(self, module: str, name: str):  # noqa: D401 - pickle API
        if (module, name) in ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise UnsafePickleError(f"refers to {module}.{name}, which is not a numpy array "
                                "constructor (loading it could run code)")


def loads_numpy(data: bytes | IO[bytes]) -> object:
    """Unpickle bytes (or a binary stream) allowing only numpy array reconstruction."""
    stream = io.BytesIO(data) if isinstance(data, (bytes, bytearray)) else data
    return NumpyOnlyUnpickler(stream).load()


def _read_header(f: IO[bytes]) -> tuple[tuple[int, ...], bool, np.dtype]:
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(f)
    if version in ((2, 0), (3, 0)):
        return np.lib.format.read_array_header_2_0(f)
    raise ValueError(f"unsupported .npy format version {version}")


# Caps on what one .npz member may make us hold. Monodepth2's KITTI Eigen gt_depths.npz holds
# 697 maps of 375x1242 float32: 1.3 GB once decompressed; 4 GiB leaves 3x room (more maps,
# float64). Real sparse LiDAR maps deflate ~14-31x (2-5 % of pixels set); a deflate bomb of
# zeros reaches ~1000x, so a member that decompresses more than 200x its stored bytes is refused
# (small members, under 16 MiB, may compress as they like).
MAX_NPZ_MEMBER_BYTES = 4 << 30
MAX_NPZ_RATIO = 200
RATIO_FLOOR_BYTES = 16 << 20
_CHUNK = 1 << 20


def check_zip_member(info: zipfile.ZipInfo, where: str, max_bytes: int, max_ratio: float,
                     ratio_floor: int = RATIO_FLOOR_BYTES) -> None:
    """Refuse a zip member whose declared uncompressed size is over `max_bytes`, or that
    decompresses more than `max_ratio` x its stored size (a zip bomb), before it is read."""
    if info.file_size > max_bytes:
        raise DataError(f"{where}: member {info.filename!r} declares {info.file_size} bytes "
                        f"uncompressed, over the cap of {max_bytes}")
    if info.file_size > ratio_floor and info.file_size > max_ratio * max(info.compress_size, 1):
        raise DataError(f"{where}: member {info.filename!r} inflates {info.compress_size} bytes to "
                        f"{info.file_size} (over {max_ratio:g}x: a zip bomb?); refused")


class _CappedReader(io.RawIOBase):
    """A read-only view of a stream that raises DataError once more than `cap` bytes are
    asked for: a pickle that declares a huge byte string is stopped before it is allocated."""

    def __init__(self, stream: IO[bytes], cap: int, where: str):
        super().__init__()
        self._stream, self._left, self._where = stream, cap, where

    def readable(self) -> bool:
        return True

    def _took(self, data: bytes, asked_past_cap: bool) -> bytes:
        if asked_past_cap or len(data) > self._left:
            raise DataError(f"{self._where}: holds more data than its cap allows; refused")
        self._left -= len(data)
        return data

    def read(self, size: int | None = -1) -> bytes:
        if size is None or size < 0:  # to the end, but never more than one byte past the cap
            return self._took(self._stream.read(self._left + 1), False)
        # a pickle asks for a byte string's full declared length: refuse it unread
        return self._took(b"" if size > self._left else self._stream.read(size), size > self._left)

    def readinto(self, buffer) -> int:  # noqa: ANN001 - io API
        data = self.read(len(buffer))
        buffer[:len(data)] = data
        return len(data)

    def readline(self, size: int | None = -1) -> bytes:
        limit = self._left + 1 if size is None or size < 0 else min(size, self._left + 1)
        return self._took(self._stream.readline(limit), False)


def _read_plain(f: IO[bytes], shape: tuple[int, ...], fortran: bool, dtype: np.dtype,
                where: str) -> np.ndarray:
    """A non-object array read in chunks straight into its own buffer (no second copy)."""
    count = math.prod(shape)
    array = np.empty(count, dtype=dtype)
    view = memoryview(array.view(np.uint8).reshape(-1))
    done = 0
    while done < len(view):
        got = f.readinto(view[done:done + _CHUNK]) if hasattr(f, "readinto") else None
        if got is None:
            chunk = f.read(min(_CHUNK, len(view) - done))
            got = len(chunk)
            view[done:done + got] = chunk
        if not got:
            raise DataError(f"{where}: truncated .npy data ({done} of {len(view)} bytes)")
        done += got
    return array.reshape(shape[::-1]).transpose() if fortran else array.reshape(shape)


def read_npy_safely(f: IO[bytes], where: str, max_bytes: int = MAX_NPZ_MEMBER_BYTES) -> np.ndarray:
    """Read one .npy stream (it need not be seekable); object arrays go through
    :class:`NumpyOnlyUnpickler`. At most `max_bytes` of array data are taken: a plain array's
    header (shape x itemsize) is checked before its buffer is allocated, an object array's
    pickle is read through a running cap."""
    try:
        shape, fortran, dtype = _read_header(f)
        if any(d < 0 for d in shape):
            raise DataError(f"{where}: header announces the shape {excerpt(str(tuple(shape)), 80)}, "
                            "with a negative size")
        if not dtype.hasobject:
            nbytes = math.prod(shape) * dtype.itemsize
            if nbytes > max_bytes:
                size = nbytes if nbytes < 10**30 else "over 10**30"
                raise DataError(f"{where}: header announces a {excerpt(str(tuple(shape)), 80)} "
                                f"{excerpt(str(dtype), 60)} array of {size} bytes, over the cap of {max_bytes}")
            return _read_plain(f, tuple(shape), fortran, dtype, where)
        array = loads_numpy(_CappedReader(f, max_bytes, where))
    except UnsafePickleError as exc:
        raise UnsafePickleError(f"{where}: refused: the pickled array {exc}") from None
    except DataError:
        raise
    except NPY_ERRORS as exc:
        detail = excerpt(str(exc) or type(exc).__name__, 160)
        raise DataError(f"{where}: not a readable .npy array ({detail})") from None
    if not isinstance(array, np.ndarray) or array.shape != tuple(shape):
        raise DataError(f"{where}: pickled data is not the {excerpt(str(tuple(shape)), 80)} array its header "
                        "announces")
    return array


def load_npz_array(path: str | Path, key: str, max_bytes: int = MAX_NPZ_MEMBER_BYTES) -> np.ndarray:
    """Array `key` of an .npz file (compressed or not), object arrays read safely.

    The member is refused before it is read when its declared size is over `max_bytes` or it
    inflates like a zip bomb (check_zip_member), then streamed under the same cap."""
    path = Path(path)
    where = f"{path}[{key}]"
    try:
        with zipfile.ZipFile(path) as zf:
            try:
                info = zf.getinfo(f"{key}.npy")
            except KeyError:
                raise DataError(f"{path}: no array named {key!r}") from None
            check_zip_member(info, where, max_bytes, MAX_NPZ_RATIO)
            with zf.open(info) as member:
                # zipfile stops at the declared size (and checks the CRC), so at most
                # min(file_size, max_bytes) bytes are ever decompressed.
                return read_npy_safely(member, where, min(info.file_size, max_bytes))
    except (OSError, *NPY_ERRORS) as exc:  # zf.open: unknown compression, encrypted member
        raise DataError(f"{path}: not a readable .npz ({excerpt(str(exc) or type(exc).__name__, 160)})") from None
