"""Files that would run code while loading are refused, and their code never runs.

Covers model checkpoints (torch.save'd pickles and plain pickles, through the Python API and
`physdepth predict`), KITTI's pickled gt_depths.npz (read with a numpy-only Unpickler), and
outputs that must never be left half-written.
"""
from __future__ import annotations

import io
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from physdepth.models.checkpoint import load_model
from physdepth.cli import main
from physdepth.errors import DataError, UserError
from physdepth.files.safe_pickle import UnsafePickleError, load_npz_array, loads_numpy


class WritesMarker:
    """Unpickling this object calls os.system, which creates a marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class CallsOpen:
    """A payload through a builtin instead of os: opens (creates) the marker for writing."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def _torch_payload(path: Path, marker: Path) -> Path:
    torch.save({"hyper_parameters": {"physdepth_config": {}}, "state_dict": {},
                "payload": WritesMarker(marker)}, path)
    return path


def _plain_pickle_payload(path: Path, marker: Path) -> Path:
    path.write_bytes(pickle.dumps(WritesMarker(marker), protocol=2))
    return path


@pytest.mark.parametrize("make", [_torch_payload, _plain_pickle_payload], ids=["torch-save", "plain-pickle"])
@pytest.mark.parametrize("name", ["model.ckpt", "weights.pt"])
def test_load_model_refuses_code_payload(make, name, tmp_path):
    marker = tmp_path / "MARKER"
    path = make(tmp_path / name, marker)
    with pytest.raises(UserError) as info:
        load_model(path)
    message = str(info.value)
    assert str(path) in message and len(message.splitlines()) == 1
    assert "refused" in message or "not a readable checkpoint" in message
    assert not marker.exists(), "the payload ran"


def test_torch_payload_message_says_it_would_run_code(tmp_path):
    path = _torch_payload(tmp_path / "evil.ckpt", tmp_path / "MARKER")
    with pytest.raises(UserError, match=r"refused: loading it would run code .*system"):
        load_model(path)


def test_payload_in_run_dir_last_ckpt_is_refused_too(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    _torch_payload(run / "checkpoints" / "last.ckpt", tmp_path / "MARKER")
    with pytest.raises(UserError, match="refused"):
        load_model(run)
    assert not (tmp_path / "MARKER").exists()


def test_cli_predict_refuses_payload_and_writes_nothing(tmp_path, capsys):
    marker = tmp_path / "MARKER"
    ckpt = _torch_payload(tmp_path / "evil.ckpt", marker)
    img = tmp_path / "a.png"
    Image.fromarray(np.full((32, 48, 3), 120, np.uint8)).save(img)
    assert main(["predict", "--checkpoint", str(ckpt), str(img), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("physdepth predict: error:")]
    assert len(lines) == 1 and "evil.ckpt" in lines[0] and "run code" in lines[0]
    assert not marker.exists() and not (tmp_path / "out").exists()


# ------------------------------------------------------------------ KITTI gt_depths.npz
def _ragged_maps() -> np.ndarray:
    maps = np.empty(3, dtype=object)  # as Monodepth2's export_gt_depth.py writes them
    for i, (h, w) in enumerate([(4, 6), (5, 7), (4, 6)]):
        maps[i] = (np.arange(h * w, dtype=np.float32).reshape(h, w) + i)
    return maps


@pytest.mark.parametrize("save", [np.savez, np.savez_compressed], ids=["savez", "savez_compressed"])
def test_ragged_gt_depths_npz_loads(save, tmp_path):
    path = tmp_path / "gt_depths.npz"
    maps = _ragged_maps()
    save(path, data=maps)
    out = load_npz_array(path, "data")
    assert out.dtype == object and out.shape == (3,)
    for got, want in zip(out, maps):
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, want)


def test_plain_npz_array_loads_without_pickle(tmp_path):
    path = tmp_path / "gt.npz"
    arr = np.random.default_rng(0).random((2, 3, 4)).astype(np.float32)
    np.savez(path, data=arr)
    np.testing.assert_array_equal(load_npz_array(path, "data"), arr)


def _malicious_npz(path: Path, payload: object) -> Path:
    """A gt_depths.npz whose 'data' member is a valid .npy header for an object array followed
    by a pickle that calls a function."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "|O", "fortran_order": False, "shape": (1,)})
    buf.write(pickle.dumps(payload, protocol=3))
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("data.npy", buf.getvalue())
    return path


@pytest.mark.parametrize("payload_cls", [WritesMarker, CallsOpen])
def test_malicious_gt_depths_npz_is_refused_without_running(payload_cls, tmp_path):
    marker = tmp_path / "MARKER"
    path = _malicious_npz(tmp_path / "gt_depths.npz", payload_cls(marker))
    with pytest.raises(UnsafePickleError, match=r"gt_depths.npz\[data\]: refused"):
        load_npz_array(path, "data")
    assert not marker.exists()
    # numpy itself would have run it: the danger is real, not hypothetical
    with np.load(path, allow_pickle=True) as z:
        z["data"]
    assert marker.exists()


def test_kitti_reader_refuses_malicious_npz(tmp_path):
    from fixtures_datasets import make_kitti

    from physdepth.data.readers.kitti import KittiDataset
    root = make_kitti(tmp_path / "kitti")
    marker = tmp_path / "MARKER"
    good = KittiDataset(root, split="test", height=32, width=96, with_sources=False)
    assert good[0]["has_depth"]  # the real ragged file goes through the safe reader
    maps = np.empty(3, dtype=object)
    maps[:] = [WritesMarker(marker)] * 3
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "|O", "fortran_order": False, "shape": (3,)})
    buf.write(pickle.dumps(maps, protocol=3))
    with zipfile.ZipFile(root / "splits" / "gt_depths.npz", "w") as zf:
        zf.writestr("data.npy", buf.getvalue())
    ds = KittiDataset(root, split="test", height=32, width=96, with_sources=False)
    with pytest.raises(DataError, match="refused"):
        ds[0]
    assert not marker.exists()


def test_restricted_unpickler_allows_only_numpy_globals():
    arr = np.arange(6, dtype=np.float64).reshape(2, 3)
    np.testing.assert_array_equal(loads_numpy(pickle.dumps(arr, protocol=3)), arr)
    with pytest.raises(UnsafePickleError, match="builtins.eval"):
        loads_numpy(pickle.dumps(eval, protocol=3))
    with pytest.raises(UnsafePickleError):
        loads_numpy(pickle.dumps(np.load, protocol=3))


def test_npz_errors_name_the_file(tmp_path):
    bad = tmp_path / "junk.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(DataError, match="junk.npz: not a readable .npz"):
        load_npz_array(bad, "data")
    other = tmp_path / "other.npz"
    np.savez(other, depth=np.zeros(2))
    with pytest.raises(DataError, match="no array named 'data'"):
        load_npz_array(other, "data")


# ------------------------------------------------------------------ never half-written
def test_failure_mid_write_leaves_no_partial_output(tmp_path, monkeypatch):
    """A crash while the bytes are being written leaves neither the file nor a temporary."""
    from physdepth.files import atomic as pio
    from physdepth.files import depthmaps as viz

    target = tmp_path / "out"

    def exploding_save(fp, arr, *a, **k):
        fp.write(b"\x93NUMPY partial")  # some bytes reach the disk, then the writer dies
        raise OSError("disk full")

    monkeypatch.setattr(np, "save", exploding_save)
    with pytest.raises(OSError, match="disk full"):
        viz.save_depth_outputs(target / "frame", np.ones((4, 5), np.float32))
    leftovers = sorted(p.name for p in target.iterdir())
    assert leftovers == ["frame_depth.png"], leftovers  # only the complete colour map, no .npy, no temp

    class Unserialisable:
        pass

    with pytest.raises(TypeError):
        pio.write_json_atomic(tmp_path / "m.json", {"x": Unserialisable()})
    assert not list(tmp_path.glob("*m.json*"))

    (tmp_path / "old.json").write_text('{"old": 1}')
    with pytest.raises(KeyboardInterrupt):
        with pio.atomic_open(tmp_path / "old.json") as fh:
            fh.write('{"new": ')
            raise KeyboardInterrupt  # e.g. Ctrl-C half-way through the write
    assert (tmp_path / "old.json").read_text() == '{"old": 1}'  # the old file survives intact
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == ["old.json"]
