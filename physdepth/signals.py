"""Keeping the process's fatal-signal handlers (faulthandler's) across a Lightning run.

Lightning's signal connector, when a Trainer is torn down, puts back for *every* signal what
``signal.getsignal`` returned before the run. For SIGSEGV, SIGBUS, SIGFPE, SIGABRT and SIGILL
that is SIG_DFL whenever the handler was installed from C, as ``faulthandler`` does, so an
in-process ``fit`` silently switched faulthandler off: a later crash printed no traceback. The C
handlers are read and written back here with sigaction(2) itself, byte for byte.
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import signal
import sys
from collections.abc import Iterator

FATAL_SIGNALS = tuple(getattr(signal, name) for name in ("SIGSEGV", "SIGBUS", "SIGFPE", "SIGABRT", "SIGILL")
                      if hasattr(signal, name))
_SIGACTION_BYTES = 512        # larger than struct sigaction on every libc (152 bytes on glibc x86-64)


def _libc() -> ctypes.CDLL | None:
    if sys.platform == "win32":
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    except OSError:
        return None


def fatal_handlers() -> dict[int, bytes]:
    """The raw C-level sigaction of each fatal signal (empty where sigaction is unavailable)."""
    libc = _libc()
    if libc is None:
        return {}
    saved = {}
    for signum in FATAL_SIGNALS:
        buf = ctypes.create_string_buffer(_SIGACTION_BYTES)
        if libc.sigaction(int(signum), None, buf) == 0:
            saved[int(signum)] = buf.raw
    return saved


def handler_addresses(saved: dict[int, bytes] | None = None) -> dict[int, int]:
    """The handler function's address of each fatal signal (0 = SIG_DFL): sa_handler is the first
    field of struct sigaction everywhere; the rest of the bytes (the libc's copy of the mask)
    need not be the same from one read to the next."""
    width = ctypes.sizeof(ctypes.c_void_p)
    return {signum: int.from_bytes(raw[:width], sys.byteorder)
            for signum, raw in (fatal_handlers() if saved is None else saved).items()}


def restore_fatal_handlers(saved: dict[int, bytes]) -> None:
    """Write back handlers read by :func:`fatal_handlers`."""
    libc = _libc()
    if libc is None:
        return
    for signum, raw in saved.items():
        libc.sigaction(signum, ctypes.create_string_buffer(raw, _SIGACTION_BYTES), None)


@contextlib.contextmanager
def keep_fatal_signal_handlers() -> Iterator[None]:
    """Run a block (a Trainer's fit) and leave SIGSEGV & co. handled as they were before it."""
    saved = fatal_handlers()
    try:
        yield
    finally:
        restore_fatal_handlers(saved)
