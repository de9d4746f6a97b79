"""Reading pickled numpy object arrays without running code from the file.

Monodepth2's ``gt_depths.npz`` stores ragged depth maps as an object array, which numpy can only
read with ``allow_pickle=True`` — and a pickle can call any function while it loads. Here the
pickle stream is read by an Unpickler that resolves only the globals numpy needs to rebuild
arrays (``_reconstruct``, ``ndarray``, ``dtype``, ``scalar``); any other global (``os.system``,
``builtins.eval``, a class with a ``__reduce__`` payload, ...) is refused before it is called.
"""
from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path
from typing import IO

import numpy as np

from .errors import DataError

# (module, name) pairs a numpy array pickle may reference; numpy 2 renamed numpy.core → numpy._core.
ALLOWED_GLOBALS = frozenset({
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
})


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
    if version == (2, 0):
        return np.lib.format.read_array_header_2_0(f)
    raise ValueError(f"unsupported .npy format version {version}")


def read_npy_safely(f: IO[bytes], where: str) -> np.ndarray:
    """Read one .npy stream; object arrays go through :class:`NumpyOnlyUnpickler`."""
    try:
        shape, fortran, dtype = _read_header(f)
        if not dtype.hasobject:
            f.seek(0)
            return np.lib.format.read_array(f, allow_pickle=False)
        array = loads_numpy(f)
    except UnsafePickleError as exc:
        raise UnsafePickleError(f"{where}: refused: the pickled array {exc}") from None
    except (ValueError, EOFError, pickle.UnpicklingError, TypeError, AttributeError) as exc:
        raise DataError(f"{where}: not a readable .npy array ({exc})") from None
    if not isinstance(array, np.ndarray) or array.shape != tuple(shape):
        raise DataError(f"{where}: pickled data is not the {tuple(shape)} array its header announces")
    return array


def load_npz_array(path: str | Path, key: str) -> np.ndarray:
    """Array `key` of an .npz file (compressed or not), object arrays read safely."""
    path = Path(path)
    where = f"{path}[{key}]"
    try:
        with zipfile.ZipFile(path) as zf:
            try:
                member = zf.open(f"{key}.npy")
            except KeyError:
                raise DataError(f"{path}: no array named {key!r}") from None
            with member:
                # zip members are not seekable everywhere; .npy headers are small, maps are not huge
                return read_npy_safely(io.BytesIO(member.read()), where)
    except (OSError, zipfile.BadZipFile) as exc:
        raise DataError(f"{path}: not a readable .npz ({exc})") from None
