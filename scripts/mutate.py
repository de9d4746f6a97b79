#!/usr/bin/env python
"""Mutation check: each listed mutation, made in a copy of the package, must fail its tests.

For every mutation: copy ``physdepth/``, ``tests/`` and ``pyproject.toml`` into a fresh temporary
folder (the working tree is never touched), replace the exact old text (it must occur exactly
once: a mutation that no longer applies is reported NOT APPLIED, never skipped), and run
``python -m pytest -q -x -p no:cacheprovider -n 0 <its tests>`` in that copy with the copy first on
PYTHONPATH. Before any test runs, ``physdepth.__file__`` is checked, with the same interpreter,
environment and folder, to lie inside the copy (the editable install must not win). An
unmutated copy runs all selected tests first: a baseline failure stops the check (a failing test
would "kill" every mutation).

    python scripts/mutate.py              # all mutations
    python scripts/mutate.py --only A1,B1
    python scripts/mutate.py --list

Exit 0 when every mutation is KILLED; 1 when any SURVIVED, did NOT APPLY, or errored; 2 when the
unmutated baseline fails.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COPIED = ("physdepth", "tests", "pyproject.toml")
TIMEOUT_S = 900


@dataclass(frozen=True)
class Mutation:
    id: str
    file: str           # relative to the repository root
    old: str            # exact text, must occur once
    new: str
    tests: tuple[str, ...]  # pytest node ids / files (relative to the root) that must catch it
    description: str
    also: tuple[tuple[str, str], ...] = ()   # further (old, new) edits of the same file, each once

    def edits(self) -> tuple[tuple[str, str], ...]:
        return ((self.old, self.new), *self.also)


LOSSES = "tests/test_losses.py"
MUTATIONS = [
    Mutation("A1", "physdepth/losses/objective.py",
             "weighted.append(cfg.rca_fidelity * fidelity)",
             "weighted.append(0 * cfg.rca_fidelity * fidelity)",
             (f"{LOSSES}::test_rca_fidelity_adds_exactly_its_weight_times_mean_abs_f_minus_red",),
             "the |f(R) - R| fidelity term multiplied by 0"),
    Mutation("A3", "physdepth/losses/objective.py",
             "depth = 1.0 / disp.clamp(1.0 / max_depth, 1.0 / min_depth)",
             "depth = 1.0 / disp",
             (f"{LOSSES}::test_photometric_term_clamps_disparity_to_the_depth_range",),
             "no disparity clamp before warping in the photometric term"),
    Mutation("A8", "physdepth/losses/rca.py",
             "    if f_r is not None:\n        valid = valid & (f_r > FR_EPS) & (f_r < 1.0)\n",
             "    if f_r is not None:\n        pass\n",
             (f"{LOSSES}::test_rca_valid_leaves_out_radiance_on_its_clamps",),
             "rca_valid ignores its f(R) argument"),
    Mutation("A9", "physdepth/losses/photometric.py",
             "TIE_BREAK_NOISE = 1e-5",
             "TIE_BREAK_NOISE = 1e-2",
             (f"{LOSSES}::test_automask_tie_break_noise_is_tiny",),
             "automask tie-break noise 1e-5 -> 1e-2"),
    Mutation("B1", "physdepth/evaluation/evaluate.py",
             'return F.interpolate(depth, size=size, mode="bilinear", align_corners=False)',
             'return F.interpolate(depth, size=size, mode="nearest")',
             ("tests/test_metrics.py::test_evaluate_resizes_bilinearly_to_the_gt_size",),
             "evaluation resize of the prediction to GT size: bilinear -> nearest"),
    Mutation("C1", "physdepth/data/sampler.py",
             "for position in range(self.start + self.rank, self.total, self.world):",
             "for position in range(self.rank, self.total, self.world):",
             ("tests/test_sampler.py::test_resume_at_any_position_continues_exactly_where_it_stopped",),
             "the sampler ignores its resume offset (restarts at position 0)"),
    Mutation("C1b", "physdepth/training/module.py",
             "world=world, start=self.resume_step * d.batch_size * world)",
             "world=world, start=0)",
             ("tests/test_sampler.py::test_training_resumes_the_data_order_at_the_checkpoint_step",),
             "the training module passes no resume offset to the sampler"),
    Mutation("D1", "physdepth/cli/commands/predict.py",
             "        elif path.is_file():\n            read_photo(path)\n",
             "        elif path.is_file():\n            pass\n",
             ("tests/test_bad_input.py::test_predict_checks_every_input_before_writing_anything",),
             "predict writes as it goes: no decode of every image up front, and the staged "
             "outputs of the good inputs are moved under --out even when a later input fails",
             also=(("        _commit(stage, out)\n    finally:\n        shutil.rmtree(stage, ignore_errors=True)\n",
                    "    finally:\n        _commit(stage, out)\n        shutil.rmtree(stage, ignore_errors=True)\n"),)),
    Mutation("D1c", "physdepth/cli/commands/predict.py",
             "        _commit(stage, out)\n    finally:\n        shutil.rmtree(stage, ignore_errors=True)\n",
             "    finally:\n        _commit(stage, out)\n        shutil.rmtree(stage, ignore_errors=True)\n",
             ("tests/test_bad_input.py::test_video_pixel_limit_is_checked_on_every_frame",),
             "a clip refused at a late frame still leaves the outputs of the frames before it"),
    Mutation("D1b", "physdepth/cli/commands/predict.py",
             '        if not Path(item).exists():\n            raise UserError(f"{item}: input not found")\n',
             "        pass\n",
             ("tests/test_bad_input.py::test_predict_checks_every_input_before_writing_anything",),
             "predict no longer refuses a missing input before writing, and commits what it staged "
             "even when it fails",
             also=(("        _commit(stage, out)\n    finally:\n        shutil.rmtree(stage, ignore_errors=True)\n",
                    "    finally:\n        _commit(stage, out)\n        shutil.rmtree(stage, ignore_errors=True)\n"),)),
    Mutation("F1", "physdepth/runtime/openvino.py",
             "        with keep_alternate_signal_stack():\n            self._core = core\n",
             "        if True:\n            self._core = core\n",
             ("tests/test_export.py::test_openvino_matches_pytorch",),
             "OpenVINO's swaps of the alternate signal stack are not undone (the silent segfault)",
             also=(("        with keep_alternate_signal_stack():\n            for name in",
                    "        if True:\n            for name in"),)),
    Mutation("E1", "physdepth/training/module.py",
             "    with keep_fatal_signal_handlers():  # Lightning's teardown would reset faulthandler's\n"
             "        trainer.fit(",
             "    if True:\n        trainer.fit(",
             ("tests/test_cli.py::test_train_writes_weights_metrics_and_predictions",),
             "an in-process fit leaves SIGSEGV & co. at SIG_DFL (faulthandler silenced)"),
]


def make_copy(dest: Path) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".test-logs")
    for name in COPIED:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=ignore)
        else:
            shutil.copy2(src, dest / name)


def apply(m: Mutation, copy: Path) -> str | None:
    """Make the mutation in the copy; the reason it cannot be made, else None."""
    path = copy / m.file
    if not path.is_file():
        return f"{m.file} not found"
    text = path.read_text()
    for i, (old, new) in enumerate(m.edits()):
        count = text.count(old)
        if count != 1:
            return f"old text {i + 1} found {count} times in {m.file} (need exactly 1)"
        text = text.replace(old, new)
    path.write_text(text)
    return None


def environment(copy: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(copy), *filter(None, [env.get("PYTHONPATH")])])
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env["PHYSDEPTH_TEST_LOGS"] = str(copy / ".test-logs")
    return env


def check_imports_copy(copy: Path, env: dict[str, str]) -> None:
    """Raise unless `import physdepth` in the copy's environment imports the copy."""
    out = subprocess.run([sys.executable, "-c", "import physdepth; print(physdepth.__file__)"],
                         cwd=copy, env=env, capture_output=True, text=True, check=True).stdout.strip()
    if not Path(out).resolve().is_relative_to(copy.resolve()):
        raise RuntimeError(f"the copy is not what is imported: physdepth from {out}, copy {copy}")


def run_tests(copy: Path, tests: tuple[str, ...]) -> tuple[int | None, str]:
    env = environment(copy)
    check_imports_copy(copy, env)
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "-n", "0", *tests]
    try:
        proc = subprocess.run(cmd, cwd=copy, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return None, f"timed out after {TIMEOUT_S} s"
    return proc.returncode, proc.stdout + proc.stderr


def last_line(output: str) -> str:
    lines = [ln for ln in output.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def first_error(output: str) -> str:
    """pytest's first `E ` line (what failed), shortened."""
    line = next((ln[1:].strip() for ln in output.splitlines() if ln.startswith("E ")), "")
    return line if len(line) <= 100 else line[:97] + "..."


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", help="comma-separated mutation ids, e.g. A1,B1")
    parser.add_argument("--list", action="store_true", help="list the mutations and exit")
    args = parser.parse_args(argv)
    selected = MUTATIONS
    if args.only:
        wanted = [s.strip() for s in args.only.split(",") if s.strip()]
        known = {m.id for m in MUTATIONS}
        unknown = [w for w in wanted if w not in known]
        if unknown:
            parser.error(f"unknown mutation id(s): {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        selected = [m for m in MUTATIONS if m.id in wanted]
    if args.list:
        for m in selected:
            print(f"{m.id:<5} {m.file:<34} {m.description}")
            for t in m.tests:
                print(f"      {t}")
        return 0

    tests = tuple(dict.fromkeys(t for m in selected for t in m.tests))
    with tempfile.TemporaryDirectory(prefix="physdepth-mutate-") as tmp:
        base = Path(tmp) / "baseline"
        make_copy(base)
        t0 = time.perf_counter()
        rc, output = run_tests(base, tests)
        if rc != 0:
            print(output)
            print(f"baseline: the unmutated code fails its tests (rc {rc}); no mutation was checked")
            return 2
        print(f"baseline: {len(tests)} test node(s) pass on the unmutated copy "
              f"({time.perf_counter() - t0:.0f} s; {last_line(output)})")

    rows = []
    for m in selected:
        with tempfile.TemporaryDirectory(prefix=f"physdepth-mutate-{m.id}-") as tmp:
            copy = Path(tmp)
            make_copy(copy)
            reason = apply(m, copy)
            if reason is not None:
                rows.append((m, "NOT APPLIED", reason))
            else:
                t0 = time.perf_counter()
                rc, output = run_tests(copy, m.tests)
                took = f"{time.perf_counter() - t0:.0f} s"
                if rc == 1:
                    rows.append((m, "KILLED", f"{took}; {last_line(output)}; {first_error(output)}"))
                elif rc == 0:
                    rows.append((m, "SURVIVED", f"{took}; {last_line(output)}"))
                else:  # timeout, collection error, no test collected: not a clean kill
                    rows.append((m, "ERROR", f"{took}; rc {rc}; {last_line(output)}"))
        print(f"{m.id}: {rows[-1][1]}", flush=True)

    print()
    width = max(len(m.description) for m, *_ in rows)
    print(f"| {'id':<4} | {'description':<{width}} | {'result':<11} | detail")
    print(f"|{'-' * 6}|{'-' * (width + 2)}|{'-' * 13}|{'-' * 30}")
    for m, status, detail in rows:
        print(f"| {m.id:<4} | {m.description:<{width}} | {status:<11} | {detail}")
    bad = [m.id for m, status, _ in rows if status != "KILLED"]
    if bad:
        print(f"\nnot killed: {', '.join(bad)}")
        return 1
    print(f"\nall {len(rows)} mutation(s) killed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
