"""Shared test fixtures, and the guards that make a crash or a leak name its test.

- Each pytest process (xdist worker) writes ``tests-<worker>-<pid>.log`` under ``PHYSDEPTH_TEST_LOGS``
  (default ``.test-logs/`` in the repository): a START line before each test, an END line with
  its outcome and duration after it, and, if the process dies on SIGSEGV & co., faulthandler's
  traceback of every thread. The last START without an END names the test that crashed;
  ``.ci/run`` prints these files when the run fails.
- faulthandler is re-armed on that file before every test, so a library that resets the fatal
  signal handlers cannot silence it; a test that leaves them changed fails in teardown, and so
  does one that leaves the thread's alternate signal stack changed (OpenVINO's CPU plugin left
  an unmapped one, and the next SIGCHLD killed the suite without a word: physdepth/signals.py).
- Under CI=true a skipped test fails the run (nothing may vanish from a green CI).
- torch's intra-op thread count is restored after every module, so no module's thread count
  depends on which modules ran before it.
- A test file's temporary folders are removed when it ends, unless one of its tests failed.
"""
from __future__ import annotations

import faulthandler
import os
import shutil
import time
from pathlib import Path

import pytest
import torch

from physdepth.signals import set_alternate_stack, alternate_stack, handler_addresses, is_mapped

_LOG = {"file": None}
_SIGNALS = {"before": None}


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _worker() -> str:
    return os.environ.get("PYTEST_XDIST_WORKER", "main")


def _log(line: str) -> None:
    if _LOG["file"] is not None:
        _LOG["file"].write(f"{time.strftime('%H:%M:%S')} {line}\n")
        _LOG["file"].flush()


def _arm_faulthandler() -> None:
    """faulthandler.enable() alone does not reinstall handlers something else replaced (it
    returns early while its own flag says enabled): disable, then enable."""
    faulthandler.disable()
    faulthandler.enable(file=_LOG["file"], all_threads=True)


def pytest_configure(config: pytest.Config) -> None:
    root = Path(os.environ.get("PHYSDEPTH_TEST_LOGS") or Path(config.rootpath) / ".test-logs")
    root.mkdir(parents=True, exist_ok=True)
    # Named by process too: two suites run at once in one checkout must not share a file.
    _LOG["file"] = open(root / f"tests-{_worker()}-{os.getpid()}.log", "w", buffering=1)  # noqa: SIM115
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers > 1:
        # The cores shared out among the workers: two workers of two threads each on two cores
        # spin against each other (a test took 150 s instead of 30).
        torch.set_num_threads(max(1, _cores() // workers))
    _log(f"pid {os.getpid()} torch {torch.__version__} threads {torch.get_num_threads()}")
    _arm_faulthandler()


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """`-n auto`: one worker per core, at most 4 (each worker holds torch, ORT and OpenVINO)."""
    return max(1, min(4, _cores()))


# The slowest files, slowest first (CPU seconds on a quiet 2-core machine, roughly). xdist
# hands out whole files in collection order (pyproject turns off its default order, by number
# of tests, which put these last); starting with the longest keeps both workers busy to the end
# instead of one finishing a 90 s file alone. Only the order changes, never what runs.
SLOWEST_FILES = ("test_determinism.py", "test_export.py", "test_plugin.py", "test_ablate.py",
                 "test_models.py", "test_physical_prior.py", "test_ddp.py", "test_bad_input.py",
                 "test_overfit.py", "test_reader_cli.py", "test_cli.py", "test_demo_browser.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(SLOWEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))   # stable within a file


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_logstart(nodeid: str, location) -> None:
    _log(f"START {nodeid}")


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    # Re-armed every test: cheap, and whatever an earlier test's libraries did to the handlers,
    # a crash in this one prints its traceback.
    _arm_faulthandler()
    _SIGNALS["before"] = handler_addresses()
    _SIGNALS["stack"] = alternate_stack()


@pytest.hookimpl(trylast=True)
def pytest_runtest_teardown(item: pytest.Item, nextitem) -> None:
    before, _SIGNALS["before"] = _SIGNALS["before"], None
    stack, _SIGNALS["stack"] = _SIGNALS.get("stack"), None
    if stack is not None and alternate_stack() != stack:
        now = alternate_stack()
        set_alternate_stack(stack)   # a stale stack would kill this process at the next signal
        raise AssertionError(f"{item.nodeid} left the thread's alternate signal stack changed "
                             f"({now[0]:#x}, {'mapped' if is_mapped(now[0]) else 'NOT MAPPED'}; "
                             "OpenVINO swaps it: physdepth/signals.py)")
    if before is not None and handler_addresses() != before:
        _arm_faulthandler()
        raise AssertionError(f"{item.nodeid} changed the fatal-signal handlers (SIGSEGV & co.): "
                             "faulthandler would stay silent on a later crash")


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.when == "call" or report.outcome != "passed":
        _log(f"END {report.nodeid} {report.when} {report.outcome} {report.duration:.2f}s")


def _in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def _fail_skip_in_ci(report) -> None:
    """Under CI=true a skip is a failure: the browser test without chromium or the OpenVINO
    parity test without OpenVINO would otherwise vanish from a green run."""
    if _in_ci() and report.skipped and not getattr(report, "wasxfail", None):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped under CI=true, which must run every test: {reason}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call):
    outcome = yield
    _fail_skip_in_ci(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _fail_skip_in_ci(outcome.get_result())


@pytest.fixture(scope="module", autouse=True)
def _restore_torch_threads():
    """Whatever a module's tests or trainings set (``train.threads``, set_num_threads), the
    next module starts with the thread count this one started with."""
    before = torch.get_num_threads()
    yield
    if torch.get_num_threads() != before:
        torch.set_num_threads(before)


@pytest.fixture(scope="module", autouse=True)
def _module_tmp_dirs_removed(request, tmp_path_factory):
    """The temporary folders a test file made (trained runs with their checkpoints: about 4 GB
    over the suite, kept to the end they would fill a small disk) are removed when the file is
    done, unless one of its tests failed: then they are left to look at. Autouse and
    module-scoped, it is set up before the file's other module fixtures and torn down after."""
    base = tmp_path_factory.getbasetemp()
    before = set(base.iterdir())
    failures = request.session.testsfailed
    yield
    if request.session.testsfailed != failures:
        return
    for path in set(base.iterdir()) - before:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="module")
def one_thread():
    """One intra-op thread for a module: on a shared 2-core machine two threads spin against
    each other and small convolutions run many times slower (a 5x slowdown measured). Restored
    afterwards. Modules opt in with ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session", autouse=True)
def _render_cache_in_tmp(tmp_path_factory):
    """Trainings cache rendered synthetic samples under ~/.cache/physdepth/render by default
    (physdepth/data/synth/cache.py): the tests' go to a temporary folder instead, subprocesses
    included (they inherit the variable), so no test writes to ~/.cache."""
    mp = pytest.MonkeyPatch()
    mp.setenv("PHYSDEPTH_CACHE_DIR", str(tmp_path_factory.mktemp("render-cache")))
    yield
    mp.undo()
