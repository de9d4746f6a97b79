"""Put the day-pretrained start of the recorded experiments back on disk, byte for byte.

    python scripts/restore_pretrained_start.py [--out runs/pretrain-start]

The start (`physdepth pretrain --preset tiny --steps 800`, 61 MB of safetensors) is not kept in the
tree: the repository holds only its record (bench/results/pretrain/pretrain.json) and checksums
(bench/results/pretrain/SHA256SUMS). The files themselves live in the git history at the commit
SHA256SUMS names, so a clone with history restores exactly the weights the recorded runs started
from; every file is checked against its checksum before it is written, and nothing is written
when one does not match. Then run the experiments with `--pretrained runs/pretrain-start`.

Without the history (a shallow clone), fetch it (`git fetch --unshallow`), or make a new start
with `physdepth pretrain --preset tiny --steps 800 --out runs/pretrain-start` (about 40 min on two
CPU cores); a new start differs from the recorded one in its bytes, so runs from it are not paired
with the recorded runs.
"""
from __future__ import annotations

import argparse
import hashlib
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECORD = Path("bench/results/pretrain")


def read_sums(path: Path) -> tuple[str, dict[str, str]]:
    """(commit, {file name: sha256}) from a SHA256SUMS file: `# commit <sha>` then
    `<sha256>  <name>` lines."""
    commit, sums = None, {}
    for line in path.read_text().splitlines():
        if line.startswith("# commit "):
            commit = line.split()[2]
        elif line.strip() and not line.startswith("#"):
            digest, name = line.split(maxsplit=1)
            sums[name.strip()] = digest
    if commit is None or not sums:
        raise SystemExit(f"{path}: expected a '# commit <sha>' line and '<sha256>  <file>' lines")
    return commit, sums


def restore(repo: Path, out: Path) -> list[Path]:
    """Write every file SHA256SUMS names, from the commit it names, into ``out`` (with
    pretrain.json); refuses, writing nothing, when git cannot give a file or a checksum differs."""
    commit, sums = read_sums(repo / RECORD / "SHA256SUMS")
    blobs = {}
    for name, digest in sums.items():
        proc = subprocess.run(["git", "-C", str(repo), "show", f"{commit}:{(RECORD / name).as_posix()}"],
                              capture_output=True)
        if proc.returncode != 0:
            raise SystemExit(f"{name}: not in the git history at {commit[:12]} "
                             f"({proc.stderr.decode(errors='replace').strip()}); see --help")
        got = hashlib.sha256(proc.stdout).hexdigest()
        if got != digest:
            raise SystemExit(f"{name}: sha256 {got[:16]}… at {commit[:12]}, expected {digest[:16]}…")
        blobs[name] = proc.stdout
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, data in blobs.items():
        tmp = out / f".{name}.tmp"
        tmp.write_bytes(data)
        tmp.replace(out / name)
        written.append(out / name)
    shutil.copyfile(repo / RECORD / "pretrain.json", out / "pretrain.json")
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "pretrain-start")
    ap.add_argument("--repo", type=Path, default=ROOT, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    written = restore(args.repo, args.out)
    print(f"restored {len(written)} files ({sum(p.stat().st_size for p in written) / 1e6:.1f} MB), "
          f"checksums verified, into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
