"""Keeping the process's signal set-up intact across libraries that change it behind its back.

- Fatal-signal handlers. Lightning's signal connector, when a Trainer is torn down, puts back for
  *every* signal what ``signal.getsignal`` returned before the run. For SIGSEGV, SIGBUS, SIGFPE,
  SIGABRT and SIGILL that is SIG_DFL whenever the handler was installed from C, as
  ``faulthandler`` does, so an in-process ``fit`` silently switched faulthandler off. The C
  handlers are read and written back here with sigaction(2) itself, byte for byte.
- The alternate signal stack. OpenVINO's CPU plugin installs its own sigaltstack on the thread
  that compiles a model and, when its objects go away, puts back the stack it saw at its last
  install: freed in another order than made (two compiled models), the thread is left with an
  alternate stack that is no longer mapped. Python installs every signal handler with
  SA_ONSTACK, so the next signal that reaches that thread (SIGCHLD, which torch's DataLoader
  handles, when any child process exits) cannot be delivered: the kernel kills the process
  with SIGSEGV (si_code SI_KERNEL) before any handler, faulthandler's included, can run. That
  was the test suite's silent segfault. :func:`keep_alternate_signal_stack` puts the stack back.
"""
from __future__ import annotations

import contextlib
import ctypes
import functools
import signal
import sys
from collections.abc import Iterator

FATAL_SIGNALS = tuple(getattr(signal, name) for name in ("SIGSEGV", "SIGBUS", "SIGFPE", "SIGABRT", "SIGILL")
                      if hasattr(signal, name))
_SIGACTION_BYTES = 512        # larger than struct sigaction on every libc (152 bytes on glibc x86-64)


@functools.lru_cache(maxsize=1)
def _libc() -> ctypes.CDLL | None:
    # The process's own symbols (libc's included): find_library would run ldconfig each call.
    if sys.platform == "win32":
        return None
    try:
        return ctypes.CDLL(None, use_errno=True)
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


class _StackT(ctypes.Structure):
    """stack_t of sigaltstack(2): Linux orders (sp, flags, size), macOS and the BSDs (sp, size, flags)."""
    _fields_ = ([("ss_sp", ctypes.c_void_p), ("ss_size", ctypes.c_size_t), ("ss_flags", ctypes.c_int)]
                if sys.platform == "darwin" or "bsd" in sys.platform else
                [("ss_sp", ctypes.c_void_p), ("ss_flags", ctypes.c_int), ("ss_size", ctypes.c_size_t)])


def alternate_stack() -> tuple[int, int, int] | None:
    """(address, size, flags) of the calling thread's alternate signal stack (address 0: none);
    None where sigaltstack is unavailable."""
    libc = _libc()
    if libc is None:
        return None
    current = _StackT()
    if libc.sigaltstack(None, ctypes.byref(current)) != 0:
        return None
    return int(current.ss_sp or 0), int(current.ss_size), int(current.ss_flags)


def set_alternate_stack(stack: tuple[int, int, int]) -> None:
    """Install an alternate signal stack as :func:`alternate_stack` returned it."""
    libc = _libc()
    if libc is not None:
        address, size, flags = stack
        libc.sigaltstack(ctypes.byref(_StackT(ss_sp=address or None, ss_size=size,
                                              ss_flags=flags & SS_DISABLE)), None)


SS_DISABLE = 4 if sys.platform == "darwin" or "bsd" in sys.platform else 2


def is_mapped(address: int) -> bool | None:
    """Whether ``address`` lies in a mapping of this process (Linux /proc/self/maps; None elsewhere)."""
    try:
        with open("/proc/self/maps") as maps:
            for line in maps:
                low, high = (int(x, 16) for x in line.split(None, 1)[0].split("-"))
                if low <= address < high:
                    return True
    except OSError:
        return None
    return False


@contextlib.contextmanager
def keep_alternate_signal_stack() -> Iterator[None]:
    """Run a block (an OpenVINO compile or release) and leave the calling thread with the
    alternate signal stack it had before it."""
    before = alternate_stack()
    try:
        yield
    finally:
        if before is not None and alternate_stack() != before:
            set_alternate_stack(before)
