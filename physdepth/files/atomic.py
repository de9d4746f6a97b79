"""Atomic file output: a result file either appears complete or not at all.

Every writer here renders into a temporary file in the destination folder (same file system, so
the final ``os.replace`` is atomic) and removes the temporary file when anything fails.
"""
from __future__ import annotations

import json
import math
import os
import stat
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from physdepth.errors import UserError


_KINDS = ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"))


def non_regular_kind(path: str | os.PathLike) -> str | None:
    """What ``path`` is when it exists and is not a regular file ("a folder", "a character
    device", ...), following symlinks; None when it is a regular file or does not exist.

    ``os.replace`` onto such a target would swap the node itself (a device, a FIFO) for a
    regular file, or fail half-way (a folder), so writers refuse it up front."""
    try:
        mode = os.stat(path).st_mode
    except OSError:  # absent (or a dangling symlink, which os.replace just overwrites)
        return None
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "a folder"
    return next((kind for test, kind in _KINDS if test(mode)), "not a regular file")


def check_regular_target(path: str | os.PathLike, what: str = "") -> None:
    """Refuse a file destination that exists and is not a regular file (one-line UserError)."""
    kind = non_regular_kind(path)
    if kind is not None:
        label = f"{what} {path}" if what else str(path)
        raise UserError(f"{label}: is {kind}, expected a regular file path")


def check_no_symlink_escape(root: str | os.PathLike, path: str | os.PathLike, what: str = "--out") -> None:
    """Refuse (one-line UserError) an output ``path`` under ``root`` that a symbolic link would
    send outside ``root``: any existing component below ``root`` (the file itself included) that
    is a symlink resolving outside it. Writing there would follow the link (a folder link) or
    replace it (a file link); neither is what a path under ``root`` means. Links that stay inside
    ``root``, and ``root`` itself being a link, are fine."""
    root, path = Path(os.path.abspath(root)), Path(os.path.abspath(path))
    try:
        rel = path.relative_to(root)
    except ValueError:
        raise UserError(f"{path}: lies outside {what} {root}") from None
    real_root = os.path.realpath(root)
    current = root
    for part in rel.parts:
        current = current / part
        if os.path.islink(current):
            target = os.path.realpath(current)
            if os.path.commonpath([real_root, target]) != real_root:
                raise UserError(f"{current}: is a symbolic link to {target}, outside {what} {root}; "
                                "not followed (remove the link or choose another output path)")


def _prepare_parent(path: Path, root: str | os.PathLike | None = None) -> None:
    """Create the destination folder; refuse a destination that exists but is not a regular
    file (a folder, a device such as /dev/null, a FIFO), or that a symlink below ``root``
    (default: the destination's own folder) sends elsewhere."""
    if root is None:
        check_no_symlink_escape(path.parent, path, "the output folder")
    else:
        check_no_symlink_escape(root, path)
    check_regular_target(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{path.parent}: cannot create output folder ({exc.strerror or exc})") from exc


def check_output_dir(path: str | os.PathLike, what: str = "--out") -> Path:
    """Refuse, before any long work, an output folder that can never be written: ``path`` is an
    existing file (or lies under one), or its nearest existing folder refuses new entries.
    Raises a one-line UserError naming ``what`` (the option) and the path.

    Nothing is left behind: ``path`` itself is not created; the write probe is a temporary
    folder in the nearest existing folder, removed at once. Returns ``path`` as a Path.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{what} {path}: is an existing file, expected a folder")
    _probe_folder(path, f"{what} {path}")
    return path


def check_output_file(path: str | os.PathLike, what: str = "--out") -> Path:
    """``check_output_dir`` for a file to write: refuses an existing folder at ``path`` and a
    parent that can never hold it. An existing regular file at ``path`` may be replaced
    (atomically); an existing folder, device or FIFO is refused."""
    path = Path(path)
    check_regular_target(path, what)
    _probe_folder(path.parent, f"{what} {path}")
    return path


def _probe_folder(folder: Path, label: str) -> None:
    existing = folder
    while not existing.exists() and existing.parent != existing:
        existing = existing.parent
    if not existing.is_dir():
        raise UserError(f"{label}: {existing} is a file, not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".physdepth-probe-", dir=existing))
    except OSError as exc:
        raise UserError(f"{label}: cannot write in {existing} ({exc.strerror or exc})") from None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path: str | os.PathLike, root: str | os.PathLike | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success move it onto ``path``.

    The temporary name keeps the suffix, so writers that infer the format from the name
    (matplotlib, PIL) still work. On any exception the temporary file is deleted and ``path``
    is left untouched (an older version of it survives intact). ``path`` may not be a symlink
    pointing out of its folder, nor lie behind one below ``root`` (the --out folder, when given):
    see :func:`check_no_symlink_escape`.
    """
    path = Path(path)
    _prepare_parent(path, root)
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}",
                                        dir=path.parent)
    except OSError as exc:
        raise UserError(f"{path}: cannot write here ({exc.strerror or exc})") from exc
    os.close(fd)
    tmp = Path(tmp_name)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual permissions
    try:
        yield tmp
        move_into_place(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def temp_beside(path: str | os.PathLike, tag: str = "tmp") -> Path:
    """A hidden per-process temporary name beside ``path`` with its suffix, for writers that fill
    a file across several calls or hand it to another step first (the ONNX export, its int8
    pass, the MP4 writer); :func:`move_into_place` finishes it."""
    path = Path(path)
    return path.with_name(f".{path.stem}.{tag}{os.getpid()}{path.suffix}")


def move_into_place(tmp: str | os.PathLike, path: str | os.PathLike) -> Path:
    """The last step of every atomic write here: ``tmp`` replaces ``path`` in one rename, so a
    reader sees the old file or the new one, never a part; a device or FIFO at ``path`` is
    refused (UserError) instead of being swapped for a file."""
    check_regular_target(path)
    os.replace(tmp, path)
    return Path(path)


def write_atomic(path: str | os.PathLike, write: Callable[[Path], Any],
                 root: str | os.PathLike | None = None) -> Path:
    """Call ``write(tmp)`` on a temporary path beside ``path``, then move it onto ``path``
    (:func:`atomic_path`); returns ``path``."""
    with atomic_path(path, root) as tmp:
        write(tmp)
    return Path(path)


@contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs: Any) -> Iterator[IO]:
    """``open`` whose result appears at ``path`` only when the ``with`` block succeeds."""
    if not mode.startswith(("w", "x")):
        raise ValueError(f"atomic_open: mode must write a new file, got {mode!r}")
    with atomic_path(path) as tmp:
        with open(tmp, mode.replace("x", "w"), **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())


def json_ready(obj: Any) -> Any:
    """Turn a result tree into strict JSON values: NaN/Inf become null, tuples lists,
    numpy/torch scalars and arrays Python numbers and lists, paths strings."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, (str, int)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if hasattr(obj, "tolist"):  # numpy arrays / scalars, torch tensors
        return json_ready(obj.tolist())
    raise TypeError(f"json_ready: cannot store a {type(obj).__name__} in JSON")


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int = 2) -> Path:
    """Write ``obj`` as strict JSON (NaN → null) atomically; returns the path written."""
    text = json.dumps(json_ready(obj), indent=indent, allow_nan=False) + "\n"  # fails before any file exists
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(text)
    return Path(path)


def save_figure_atomic(fig: Any, path: str | os.PathLike, **savefig_kwargs: Any) -> Path:
    """Save a matplotlib figure atomically (format from the suffix of ``path``)."""
    path = Path(path)
    fmt = savefig_kwargs.pop("format", path.suffix.lstrip(".") or "png")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=fmt, **savefig_kwargs)
    return path
