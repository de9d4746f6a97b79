"""Property-based fuzzing of every reader of user files: each input gives exactly one of two outcomes.

Either a clean refusal — a UserError (a ConfigError for configs, which the CLI turns into the same
one-line message) whose message is one short line naming the file or value — or a valid result,
whose defining property is checked (intrinsics finite with positive focal lengths, lengths that
match, values of the declared type, an array equal to the one written). Any other exception is a
reader bug. Covered: split files of the folder / KITTI / RobotCar / nuScenes readers (and the
nuScenes frame lists), `--data` specs and their options, calib.json, KITTI calib_cam_to_cam.txt,
RobotCar / nuScenes intrinsic.npy, speed.txt, KITTI OXTS and timestamps, RobotCar vo.csv, YAML
configs and `section.key=value` overrides, safetensors headers (random JSON and random bytes) with
the config in their metadata, gt_depths.npz files (random arrays, mutated bytes, corrupt zips, and
the maps the KITTI reader then serves) and the metadata of exported ONNX files.

Example counts are fixed and derandomized (CI runs the same examples each time, in a few
seconds). PHYSDEPTH_FUZZ_SCALE=N multiplies them and draws new examples each run, to hunt for bugs.
The regression cases (`@example`) are the inputs that found bugs here.
"""
from __future__ import annotations

import io
import json
import math
import os
import struct
import zipfile
from pathlib import Path
from typing import Any, get_type_hints

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from physdepth.models import checkpoint as ckpt_mod
from physdepth.constants import CONFIG_KEY
from physdepth.files.safetensors import read_safetensors_header
from physdepth.config import Config, ConfigError, apply_overrides, load_config
from physdepth.data import registry
from physdepth.data.readers.folder import FolderDataset, read_calib, read_speed, read_split, write_calib, write_frame
from physdepth.data.readers.kitti import (KittiDataset, camera_intrinsics, npz_length, parse_timestamp, read_calib_file,
                                  read_oxts_speed)
from physdepth.data.readers.nuscenes import NuScenesDataset
from physdepth.data.readers.robotcar import RobotCarDataset, VisualOdometry
from physdepth.data.readers.triplets import check_K, load_npy
from physdepth.errors import UserError
from physdepth.files.safe_pickle import load_npz_array

from fixtures_datasets import (KITTI_DATE, KITTI_DRIVE, NS_NIGHT_TRAIN, NS_TEST, RC_SCENE, make_kitti, make_nuscenes,
                               make_robotcar, rc_ts)

SCALE = int(os.environ.get("PHYSDEPTH_FUZZ_SCALE", "1"))
MESSAGE_LIMIT = 600   # "one short line": no refusal may quote a whole hostile file back


def fuzz(n: int) -> settings:
    """n examples (x PHYSDEPTH_FUZZ_SCALE), reproducible, nothing written to the repository."""
    return settings(max_examples=n * SCALE, deadline=None, database=None, derandomize=SCALE == 1,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                           HealthCheck.data_too_large, HealthCheck.filter_too_much])


def refused(exc: BaseException, *names: str) -> None:
    """The clean refusal: one short line, no traceback, naming one of `names`."""
    message = str(exc)
    assert isinstance(exc, (UserError, ConfigError)), type(exc)
    assert message and len(message.splitlines()) == 1 and "\n" not in message and "\r" not in message, message[:300]
    assert len(message) <= MESSAGE_LIMIT, f"{len(message)} characters: {message[:300]}..."
    assert "Traceback" not in message
    assert any(n in message for n in names), (names, message[:300])


def outcome(fn, *names: str) -> Any:
    """fn()'s result, or None after checking that it refused cleanly; anything else propagates."""
    try:
        return fn()
    except (UserError, ConfigError) as exc:
        refused(exc, *names)
        return None


def check_intrinsics(K: np.ndarray) -> None:
    K = np.asarray(K)
    assert K.shape == (3, 3) and K.dtype == np.float32 and np.isfinite(K).all()
    assert K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1 and K[0, 1] == K[1, 0] == K[2, 0] == K[2, 1] == 0


def write_text_or_bytes(path: Path, content: str | bytes) -> None:
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")


# ----------------------------------------------------------------------------- strategies
# Characters that break naive parsers: other scripts' digits (str.isdigit says yes, int says
# no for some), superscripts, full-width digits, line separators str.splitlines() honours, NUL.
TRICKY_CHARS = "0123456789-+#.,:eE_ \t/\\²³¹١٢٣１２①Ⅻ\u00a0\u2028\u0085\x0b\x1c\x00\x7fé𝟘"
TRICKY_TOKENS = ["-----", "#", "--5", "-1", "+3", "0", "00", "1_000", "1e5", "nan", "inf", "-inf", "NaN",
                 "1" * 5000, "9" * 400, "²", "١٢", "１２", "x" * 2000, "l", "r", "2", "3", "4", "\u2028", ""]


def tokens(*good: str) -> st.SearchStrategy[str]:
    return st.one_of(st.sampled_from([*good, *TRICKY_TOKENS]), st.text(TRICKY_CHARS, max_size=8),
                     st.text(max_size=6))


def lines_file(*good: str, max_lines: int = 6) -> st.SearchStrategy[str | bytes]:
    """A list file: lines of tokens (good ones and hostile ones) joined by assorted separators;
    sometimes invalid UTF-8 bytes."""
    line = st.lists(tokens(*good), max_size=4).map(" ".join)
    sep = st.sampled_from([" ", "\t", "  "])
    text = st.lists(st.tuples(line, sep), max_size=max_lines).map(
        lambda rows: "".join(f"{ln}\n" for ln, _ in rows))
    raw = st.binary(max_size=40).map(lambda b: b"ok 1\n" + b + b"\xff\xfe\n")
    return st.one_of(text, text, text, raw)


NUMBER_TEXT = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                        st.integers(-10**6, 10**6).map(str), st.sampled_from(TRICKY_TOKENS),
                        st.text(TRICKY_CHARS, max_size=6))
JSON_SCALAR = st.one_of(st.none(), st.booleans(), st.integers(), st.integers(-10**500, 10**500),
                        st.floats(), st.text(max_size=8))
JSON_VALUE = st.recursive(JSON_SCALAR, lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                               st.dictionaries(st.text(max_size=4), inner,
                                                                               max_size=3)),
                          max_leaves=8)


def json_text(value: Any) -> str:
    return json.dumps(value, allow_nan=True)


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def folder_root(tmp_path_factory) -> Path:
    """Folder format: sequence s0 with frames 0-3 (rgb only), a root calib.json."""
    root = tmp_path_factory.mktemp("folder")
    rgb = np.full((16, 16, 3), 128, np.uint8)
    for f in range(4):
        write_frame(root, "s0", f, rgb)
    write_calib(root / "calib.json", np.array([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]]))
    return root


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory) -> Path:
    return make_kitti(tmp_path_factory.mktemp("kitti"))


@pytest.fixture(scope="module")
def robotcar_root(tmp_path_factory) -> Path:
    return make_robotcar(tmp_path_factory.mktemp("robotcar"))


@pytest.fixture(scope="module")
def nuscenes_root(tmp_path_factory) -> Path:
    return make_nuscenes(tmp_path_factory.mktemp("nuscenes"))


# ----------------------------------------------------------------------------- split files
@fuzz(50)
@given(content=lines_file("s0", "s1", "1", "2", "3"))
@example(content="s0 ²\n")        # str.isdigit accepts '²', int() does not
@example(content="s0 --5\n")      # lstrip('-') took both minus signs
@example(content="s0 " + "1" * 5000 + "\n")   # over int()'s 4300-digit limit
@example(content=b"s0 1\n\xff\n")  # not UTF-8
@example(content="s0 " + "x" * 5000 + "\n")   # a long line is quoted shortened
def test_folder_split_lines(content, folder_root, tmp_path):
    path = tmp_path / "split.txt"
    write_text_or_bytes(path, content)
    entries = outcome(lambda: read_split(path), "split.txt")
    if entries is None:
        return
    assert entries and all(isinstance(s, str) and s and not any(c.isspace() for c in s) and "#" not in s
                           and isinstance(f, int) for s, f in entries)
    (folder_root / "val.txt").write_bytes(path.read_bytes())
    for with_sources in (False, True):
        ds = outcome(lambda: FolderDataset(folder_root, "val", 16, 16, with_sources=with_sources), "val.txt")
        if ds is not None:
            assert len(ds) + ds.skipped == len(entries) and len(ds) >= 1
            for seq, frame, img, sources in ds.entries:
                assert img.is_file() and len(sources) == (2 if with_sources else 0)
                check_intrinsics(ds._calib[seq])


KITTI_LINE = f"{KITTI_DATE}/{KITTI_DRIVE}"


@fuzz(50)
@given(content=lines_file(KITTI_LINE, f"{KITTI_DATE}/x", "a/b/c", "1", "2", "3", "0000000002", "l", "r"))
@example(content=f"{KITTI_LINE} ²\n")
@example(content=f"{KITTI_LINE} {'1' * 5000} l\n")
@example(content=f"{KITTI_LINE} 2 l\n{KITTI_LINE} 3 " + "r" * 3000 + "\n")
def test_kitti_split_lines(content, kitti_root, tmp_path):
    path = tmp_path / "kitti_split.txt"
    write_text_or_bytes(path, content)
    for with_sources, split in ((False, "val"), (True, "train")):
        ds = outcome(lambda: KittiDataset(kitti_root, split, 32, 64, with_sources, split_file=path),
                     "kitti_split.txt")
        if ds is not None:
            assert len(ds) >= 1
            for e in ds.entries:
                assert e.target.is_file() and len(e.sources) == len(e.distance) == (2 if with_sources else 0)
                assert all(math.isnan(d) or d >= 0 for d in e.distance)
                check_intrinsics(e.K)


RC_TOKENS = [str(rc_ts(i)) for i in range(10)]


@fuzz(50)
@given(content=lines_file(*RC_TOKENS, "-----"))
@example(content=f"{rc_ts(1)}\n²\n")
@example(content=f"{rc_ts(1)} {rc_ts(2)} {'1' * 5000}\n")
def test_robotcar_split_lines(content, robotcar_root, tmp_path):
    path = tmp_path / "rc_split.txt"
    write_text_or_bytes(path, content)
    for with_sources, split in ((False, "val"), (True, "train")):
        ds = outcome(lambda: RobotCarDataset(robotcar_root, split, 32, 64, with_sources, split_file=path,
                                             crop="none"), "rc_split.txt")
        if ds is not None:
            assert len(ds) >= 1
            for e in ds.entries:
                assert e.target.is_file() and all(p.is_file() for p in e.sources)
                assert len(e.sources) == len(e.distance) == (2 if with_sources else 0)
                check_intrinsics(e.K)


@fuzz(30)
@given(split=lines_file(*NS_NIGHT_TRAIN, "scene-day", "../sequences", *NS_TEST),
       frames=lines_file("n008__CAM_FRONT__1532621809112404.jpg", "x.jpg", "../x.jpg", "file_list.txt"))
def test_nuscenes_split_and_frame_lines(split, frames, nuscenes_root, tmp_path):
    path = tmp_path / "ns_split.txt"
    write_text_or_bytes(path, split)
    test = outcome(lambda: NuScenesDataset(nuscenes_root, "test", 32, 64, False, split_file=path), "ns_split.txt")
    if test is not None:
        assert len(test) >= 1 and all(e.target.is_file() and e.depth.is_file() for e in test.entries)
    scene = nuscenes_root / "sequences" / "scene-fuzz"
    if not scene.is_dir():
        scene.mkdir()
        np.save(scene / "intrinsic.npy", np.array([[50.0, 0, 30], [0, 50.0, 20], [0, 0, 1]]))
        for name in ("a.jpg", "b.jpg", "c.jpg"):
            (scene / name).write_bytes((nuscenes_root / "sequences" / "scene-0001").glob("*.jpg").__next__()
                                       .read_bytes())
    write_text_or_bytes(scene / "file_list.txt", frames)
    path.write_text("scene-fuzz\n")
    ds = outcome(lambda: NuScenesDataset(nuscenes_root, "train", 32, 64, True, split_file=path),
                 "file_list.txt", "ns_split.txt")
    if ds is not None:
        assert len(ds) >= 1 and all(len(e.sources) == 2 and e.target.is_file() for e in ds.entries)


# ----------------------------------------------------------------------------- --data specs
SPEC_OPTIONS = {"kitti": ["min_distance", "max_depth", "crop", "gt", "condition", "split_file", "gt_root"],
                "robotcar": ["min_distance", "max_depth", "crop", "scene", "vo_file"],
                "nuscenes": ["max_depth", "crop", "condition"],
                "folder": ["condition"]}
PATH_OPTIONS = ("split_file", "gt_root", "vo_file", "scene")
OPTION_VALUE = st.one_of(st.sampled_from(["40", "80", "0.5", "1e-3", "none", "1152x640", "64x32", "abc", "[1]",
                                          "{a: 1}", "-1", "nan", ".inf", "null", "1" * 400, "&a [*a]",
                                          "!!python/object:os.system", "x" * 2000]),
                         st.text(TRICKY_CHARS.replace(",", ""), max_size=10))


@fuzz(40)
@given(kind=st.sampled_from(sorted(SPEC_OPTIONS)), data=st.data())
@example(kind="kitti", data=None)
def test_data_spec_options(kind, data, kitti_root, robotcar_root, nuscenes_root, folder_root):
    root = {"kitti": kitti_root, "robotcar": robotcar_root, "nuscenes": nuscenes_root, "folder": folder_root}[kind]
    if data is None:   # regression: float('abc') in the reader escaped as a ValueError
        opts = [("min_distance", "abc")]
    else:
        opts = data.draw(st.lists(st.tuples(st.sampled_from(SPEC_OPTIONS[kind]), OPTION_VALUE), max_size=2))
    # paths are printed as they are in every message of the project: none with a line break here
    opts = [(k, "".join(v.splitlines()) if k in PATH_OPTIONS else v) for k, v in opts]
    spec = f"{kind}:{root}" + "".join(f",{k}={v}" for k, v in opts)
    split = "val" if kind in ("kitti", "folder") else "test" if kind == "nuscenes" else "test"
    if kind == "folder":
        (root / "val.txt").write_text("s0 1\ns0 2\n")
    ds = outcome(lambda: registry.build_dataset(spec, split, 32, 64, with_sources=False), "--data", str(root),
                 *(k for k, _ in opts), *(v.strip() for _, v in opts if v.strip()),
                 *(str(Path(v.strip())) for _, v in opts if v.strip()))   # as a Path prints it: '0/' is 0
    if ds is not None:
        assert len(ds) >= 1
        proto = outcome(lambda: registry.default_protocol(spec), "--data", "max_depth", "min_depth")
        if proto is not None:
            assert proto["dataset"] == spec


@fuzz(80)
@given(spec=st.one_of(st.text(max_size=30), st.builds(
    lambda k, loc, opts: f"{k}:{loc}" + "".join(f",{o}" for o in opts),
    st.sampled_from([*registry.KINDS, "", "x"]), st.text(TRICKY_CHARS, max_size=8),
    st.lists(st.text(TRICKY_CHARS.replace(",", "") + "=", max_size=8), max_size=3))))
def test_data_spec_strings(spec):
    parsed = outcome(lambda: registry.parse_spec(spec), "--data")
    if parsed is not None:
        assert parsed.kind in registry.KINDS and parsed.location
        assert all(isinstance(k, str) and isinstance(v, str) for k, v in parsed.options)


# ----------------------------------------------------------------------------- intrinsics
CALIB_KEYS = ("fx", "fy", "cx", "cy")


CALIB_FIELD = st.one_of(st.floats(), st.integers(-10**400, 10**400), JSON_SCALAR, NUMBER_TEXT, JSON_VALUE)
CALIB_KEYED = st.dictionaries(st.sampled_from(CALIB_KEYS + ("k",)), CALIB_FIELD, min_size=3).map(json_text)
CALIB_DOCUMENTS = st.one_of(CALIB_KEYED, CALIB_KEYED, CALIB_KEYED, JSON_VALUE.map(json_text),
                            st.integers(500, 20_000).map(lambda n: "[" * n), st.binary(max_size=30),
                            st.text(max_size=40))


@fuzz(60)
@given(content=CALIB_DOCUMENTS)
@example(content='{"fx": 1' + "0" * 400 + ', "fy": 1, "cx": 1, "cy": 1}')    # float(int) overflows
@example(content='{"fx": ' + "1" * 5000 + ', "fy": 1, "cx": 1, "cy": 1}')    # over int()'s digit limit
@example(content="[" * 100_000)                                                 # RecursionError
@example(content=b"\xff\xfe{}")
@example(content='{"fx": 1.0, "fy": 8.5e-84, "cx": 0.0, "cy": 0.0}')      # fy is 0 in float32
@example(content='{"fx": 1.0, "fy": 3.4028235677973366e+38, "cx": 0.0, "cy": 0.0}')   # inf in float32
def test_calib_json(content, tmp_path):
    path = tmp_path / "calib.json"
    write_text_or_bytes(path, content)
    K = outcome(lambda: read_calib(path), "calib.json")
    if K is not None:
        check_intrinsics(K)


CALIB_NUMBER = st.one_of(st.floats(-1e3, 1e3).map(repr), NUMBER_TEXT)
CALIB_ROW = st.tuples(st.sampled_from(["P_rect_02", "S_rect_02", "P_rect_03", "K_02", "P_rect_02 "]),
                      st.one_of(*(st.lists(CALIB_NUMBER, min_size=n, max_size=n)
                                  for n in (12, 12, 12, 2, 2, 11, 13, 0)))
                      ).map(lambda row: f"{row[0]}: " + " ".join(row[1]))
KITTI_CALIB_FILES = st.one_of(st.binary(max_size=40), *[st.lists(CALIB_ROW, max_size=4).map(
    lambda rows: "\n".join(["calib_time: 09-Jan-2012 13:57:47", *rows]) + "\n")] * 9)


@fuzz(40)
@given(content=KITTI_CALIB_FILES)
@example(content="P_rect_02: 100 0 64 0 0 100 20 0 0 0 1 0\nS_rect_02: inf 40\n")   # int(round(inf))
@example(content="P_rect_02: 100 0 64 0 0 100 20 0 0 0 1 0\nS_rect_02: nan 40\n")
@example(content="P_rect_02: 100 0 64 0 0 100 20 0 0 0 1 0\nS_rect_02: 0 40\n")     # K scaled by w / 0
@example(content=b"P_rect_02: \xff\n")
def test_kitti_calib_file(content, tmp_path):
    path = tmp_path / "calib_cam_to_cam.txt"
    write_text_or_bytes(path, content)
    got = outcome(lambda: camera_intrinsics(read_calib_file(path), "02", path), "calib_cam_to_cam.txt")
    if got is not None:
        K, size = got
        check_intrinsics(K)
        assert size is None or (all(isinstance(v, int) and v > 0 for v in size) and len(size) == 2)


INTRINSIC_ARRAYS = st.one_of(
    hnp.arrays(st.sampled_from([np.float32, np.float64, np.int64, np.uint8, np.bool_, np.complex64]),
               hnp.array_shapes(min_dims=0, max_dims=3, max_side=5)),
    hnp.arrays(st.sampled_from(["<U3", "S2", "datetime64[s]", "timedelta64[s]"]),
               st.sampled_from([(3, 3), (4, 4), (3,)])),
    st.just(np.zeros((3, 3), dtype=[("a", "<f4"), ("b", "<i4")])))


@fuzz(40)
@given(array=INTRINSIC_ARRAYS, corrupt=st.one_of(st.none(), st.binary(max_size=20)))
@example(array=np.array([["a"] * 3] * 3), corrupt=None)       # float('a') in check_K
@example(array=np.zeros((3, 3), dtype=[("a", "<f4"), ("b", "<i4")]), corrupt=None)
def test_intrinsic_npy(array, corrupt, tmp_path):
    path = tmp_path / "intrinsic.npy"
    np.save(path, array)
    if corrupt is not None:
        data = path.read_bytes()
        path.write_bytes(data[:len(data) // 2] + corrupt)
    K = outcome(lambda: check_K(load_npy(path, str(path)), str(path)), "intrinsic.npy")
    if K is not None:
        assert K.shape == (3, 3) and np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0


# ----------------------------------------------------------------------------- velocities
@fuzz(60)
@given(content=lines_file("0", "1", "2", "0.5", "12.25", "-0.5", "1e-3"))
@example(content="inf\n")      # not a distance
@example(content="0 -3\n")     # a negative distance
@example(content=b"\xff\n")
def test_speed_txt(content, tmp_path):
    path = tmp_path / "speed.txt"
    write_text_or_bytes(path, content)
    speed = outcome(lambda: read_speed(path), "speed.txt")
    if speed is not None:
        assert all(isinstance(k, int) and isinstance(v, float) for k, v in speed.items())
        assert all(math.isnan(v) or (math.isfinite(v) and v >= 0) for v in speed.values()), speed


@fuzz(50)
@given(values=st.lists(st.one_of(st.floats(-50, 50).map(repr), NUMBER_TEXT), max_size=32),
       stamp=st.one_of(st.just("2011-09-26 13:02:25.964389445"), st.text(TRICKY_CHARS + "T", max_size=30)))
@example(values=["0"] * 8 + ["inf", "0", "0"], stamp="2011-09-26 13:02:25.5")
@example(values=["0"] * 8 + ["1e200", "1e200", "0"], stamp="2011-09-26 13:02:25.5")   # squares overflow
def test_kitti_oxts_and_timestamps(values, stamp, tmp_path):
    path = tmp_path / "0000000000.txt"
    path.write_text(" ".join(values) + "\n")
    speed = outcome(lambda: read_oxts_speed(path), "0000000000.txt")
    if speed is not None:
        assert isinstance(speed, float) and math.isfinite(speed) and speed >= 0
    try:
        day, sec = parse_timestamp(stamp)
    except ValueError:   # the caller (KittiDataset) turns it into a DataError naming file:line
        return
    assert isinstance(day, int) and math.isfinite(sec)


VO_FIELD = st.one_of(st.sampled_from([str(rc_ts(i)) for i in range(4)]), NUMBER_TEXT, st.text(max_size=4))


@fuzz(40)
@given(rows=st.lists(st.lists(VO_FIELD, min_size=0, max_size=9), max_size=6),
       raw=st.one_of(st.none(), st.binary(max_size=20)))
@example(rows=[[str(rc_ts(1)), str(rc_ts(0)), "inf", "0", "0"]], raw=None)
@example(rows=[["1", "0", "1e200", "1e200", "0"]], raw=None)                 # step**2 overflows
@example(rows=[], raw=b"1,0,\x00,0,0\n")                                      # csv.Error: NUL
@example(rows=[], raw=b"\xff\xfe,\n")
@example(rows=[["1", "0", "x" * 200_000]], raw=None)                          # csv field limit
def test_robotcar_vo_csv(rows, raw, tmp_path):
    path = tmp_path / "vo.csv"
    text = "source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw\n" + "".join(",".join(r) + "\n" for r in rows)
    path.write_bytes(text.encode() + (raw or b""))
    vo = outcome(lambda: VisualOdometry(path), "vo.csv")
    if vo is not None:
        stamps = list(vo.cum)
        for a in stamps[:4]:
            for b in stamps[:4]:
                d = vo.distance(a, b)
                assert math.isnan(d) or (math.isfinite(d) and d >= 0)


# ----------------------------------------------------------------------------- configs
HINTS = {name: get_type_hints(type(getattr(Config(), name))) for name in ("model", "loss", "data", "train")}
CONFIG_SCALAR = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.integers(-10**400, 10**400),
                          st.floats(), st.text(TRICKY_CHARS, max_size=6), st.sampled_from(["lite", "tiny", "R"]))
CONFIG_VALUE = st.recursive(CONFIG_SCALAR, lambda inner: st.lists(inner, max_size=4), max_leaves=6)


def check_types(cfg: Config) -> None:
    """The valid outcome of a config reader: every field holds its declared type."""
    for section, hints in HINTS.items():
        for key, typ in hints.items():
            value = getattr(getattr(cfg, section), key)
            text = str(typ)
            if value is None:
                assert "None" in text, (section, key, typ)
            elif typ is bool:
                assert isinstance(value, bool), (section, key, value)
            elif typ is int:
                assert isinstance(value, int) and not isinstance(value, bool), (section, key, value)
            elif typ is float or text.startswith("float"):
                assert isinstance(value, float), (section, key, value)
            elif text.startswith("list"):
                assert isinstance(value, list) and all(type(v) is int for v in value), (section, key, value)
            elif typ is str or text.startswith("str"):
                assert isinstance(value, str), (section, key, value)


CONFIG_SECTIONS = ("model", "loss", "data", "train", "other", 1)
SECTION_BODY = {sec: st.dictionaries(st.sampled_from([*HINTS.get(sec, {}), "preset", "mu_lambda", "nope"]),
                                     CONFIG_VALUE, max_size=3) for sec in CONFIG_SECTIONS}
CONFIG_TREE = st.fixed_dictionaries({}, optional=SECTION_BODY).map(yaml.safe_dump)
CONFIG_SECTION_ANY = st.fixed_dictionaries({}, optional={sec: st.one_of(body, CONFIG_VALUE)
                                                         for sec, body in SECTION_BODY.items()}).map(yaml.safe_dump)
CONFIG_DOCUMENTS = st.one_of(CONFIG_TREE, CONFIG_TREE, CONFIG_TREE, CONFIG_SECTION_ANY, st.binary(max_size=40),
                             st.text(TRICKY_CHARS + "{}[]:&*!|>'\"\n", max_size=60))


@fuzz(50)
@given(content=CONFIG_DOCUMENTS)
@example(content="model: 5\n")             # "preset" in 5
@example(content="model: preset\n")        # "preset"["preset"]
@example(content="loss:\n  rca: 1" + "0" * 400 + "\n")    # float(int) overflows
@example(content="loss:\n  rca_attach_weight: [1]\n")     # float | None took anything
@example(content="model:\n  init_depth: abc\n")
@example(content=b"\xff\xfe")
def test_config_yaml(content, tmp_path):
    path = tmp_path / "cfg.yaml"
    write_text_or_bytes(path, content)
    cfg = outcome(lambda: load_config(path), "cfg.yaml")
    if cfg is not None:
        check_types(cfg)


OVERRIDE_KEY = st.one_of(st.sampled_from([f"{s}.{k}" for s, h in HINTS.items() for k in h] + ["model.preset"]),
                         st.text(TRICKY_CHARS + ".=", max_size=10))
OVERRIDE_VALUE = st.one_of(CONFIG_SCALAR.map(lambda v: yaml.safe_dump(v).removesuffix("\n...\n").strip()),
                           st.text(TRICKY_CHARS + "{}[]:&*!|>'\"=", max_size=12),
                           st.sampled_from(["1" + "0" * 400, "[1, 2]", "[" * 50, "&a [*a, *a]", "!!binary aGk=",
                                            "2020-01-01", "~", "0x10", "1e400", ".nan"]))


@fuzz(80)
@given(items=st.lists(st.tuples(OVERRIDE_KEY, OVERRIDE_VALUE).map("=".join), min_size=1, max_size=3))
@example(items=["loss.rca=1" + "0" * 400])
@example(items=["loss.rca_attach_weight=[1]"])
@example(items=["model.init_depth=abc"])
def test_config_overrides(items):
    cfg = outcome(lambda: apply_overrides(Config(), list(items)), "override", "preset", *items)
    if cfg is not None:
        check_types(cfg)


# ----------------------------------------------------------------------------- safetensors
DTYPES = ["F32", "F16", "BF16", "I64", "U8", "BOOL", "F64", "X9", "", "f32"]
DIM = st.one_of(st.integers(0, 6), st.integers(-3, 10**12), st.floats(0, 4), st.booleans(), st.text(max_size=2))


ST_ITEMSIZE = {"F32": 4, "F16": 2, "BF16": 2, "I64": 8, "F64": 8}
ST_ODD_SHAPE = st.lists(DIM, max_size=4)
ST_SHAPE = st.one_of(st.lists(st.integers(0, 4), max_size=3), st.lists(st.integers(0, 4), max_size=3),
                     st.lists(st.integers(0, 4), max_size=3), ST_ODD_SHAPE)
ST_ENTRY = st.tuples(st.sampled_from(DTYPES), ST_SHAPE, st.sampled_from([None, None, 0, 1, 7]),
                     st.sampled_from(["t", "t", "t", "x" * 300, "\u2028", ""]),
                     st.one_of(*[st.none()] * 5, JSON_VALUE, ST_ODD_SHAPE.map(lambda d: ("offsets", d))))
ST_META_VALUE = st.one_of(st.text(max_size=6), st.just("{" * 3000), JSON_SCALAR, JSON_VALUE.map(json_text),
                          st.just('{"model": 5}'), st.just("1" * 5000))
ST_META = st.one_of(st.none(), st.just({CONFIG_KEY: "{}"}),
                    st.dictionaries(st.sampled_from([CONFIG_KEY, "format", "k"]), ST_META_VALUE, max_size=2),
                    JSON_VALUE)


@st.composite
def safetensors_files(draw) -> bytes:
    """Random bytes, a random header length, a random JSON header, or a header of tensor entries
    (sizes that fit or lie, odd shapes, odd entries) with random metadata and data lengths."""
    mode = draw(st.sampled_from(["header", "header", "header", "json", "bytes", "length"]))
    if mode == "bytes":
        return draw(st.binary(max_size=64))
    if mode == "length":
        return struct.pack("<Q", draw(st.integers(0, 2**64 - 1))) + draw(st.binary(max_size=32))
    if mode == "json":
        blob = json_text(draw(JSON_VALUE)).encode()
        return struct.pack("<Q", len(blob)) + blob + draw(st.binary(max_size=16))
    header: dict[str, Any] = {}
    offset = 0
    for i, (dtype, shape, size, name, odd) in enumerate(draw(st.lists(ST_ENTRY, max_size=3))):
        if size is None:   # the size the shape says
            try:
                size = math.prod(int(d) for d in shape) * ST_ITEMSIZE.get(dtype, 1)
            except (TypeError, ValueError):
                size = 4
        size = min(size, 1 << 16)
        entry: Any = {"dtype": dtype, "shape": shape, "data_offsets": [offset, offset + size]}
        if isinstance(odd, tuple) and odd[:1] == ("offsets",):
            entry["data_offsets"] = odd[1]
        elif odd is not None:
            entry = odd
        header[f"{name}{i}" if name == "t" else name] = entry
        offset += size
    meta = draw(ST_META)
    if meta is not None:
        header["__metadata__"] = meta
    blob = json.dumps(header, allow_nan=True).encode()
    n = len(blob) + draw(st.sampled_from([0, 0, 0, 1, -1, 8]))
    data = bytes(max(0, offset + draw(st.sampled_from([0, 0, 0, 1, -1]))))
    return struct.pack("<Q", max(n, 0)) + blob + b" " * max(0, n - len(blob)) + data


class _Built(Exception):
    """Raised instead of building a model: the file's config passed every check."""


@fuzz(90)
@given(content=safetensors_files())
@example(content=b"")
@example(content=struct.pack("<Q", 2**63) + b"{}")
@example(content=(lambda b: struct.pack("<Q", len(b)) + b)(json.dumps(
    {"__metadata__": {CONFIG_KEY: "1" * 5000}}).encode()))            # int() digit limit in json.loads
@example(content=(lambda b: struct.pack("<Q", len(b)) + b)(json.dumps(
    {"__metadata__": {CONFIG_KEY: '{"model": 5}'}}).encode()))        # "preset" in 5
@example(content=(lambda b: struct.pack("<Q", len(b)) + b + bytes(0))(json.dumps(
    {"w": {"dtype": "F32", "shape": [0] * 5000, "data_offsets": [0, 4]}}).encode()))   # quoted shape
def test_safetensors_header(content, tmp_path):
    path = tmp_path / "w.safetensors"
    path.write_bytes(content)
    got = outcome(lambda: read_safetensors_header(path, max_tensor=1 << 20, max_total=1 << 21), "w.safetensors")
    if got is not None:
        metadata, tensors = got
        assert isinstance(metadata, dict) and all(isinstance(k, str) and isinstance(v, str)
                                                  for k, v in metadata.items())
        n = struct.unpack("<Q", content[:8])[0]
        ends = [e["data_offsets"][1] for e in tensors.values()]
        assert 8 + n + max(ends, default=0) == len(content)
        assert sum(e["data_offsets"][1] - e["data_offsets"][0] for e in tensors.values()) <= 1 << 21
    # the whole load path: header, config in the metadata, validation; no model is ever built
    with pytest.MonkeyPatch.context() as mp:
        import physdepth.models.build as build
        mp.setattr(build, "build_model", lambda cfg: (check_types(cfg), (_ for _ in ()).throw(_Built()))[1])
        mp.setattr(ckpt_mod, "_safetensors_tensors", lambda p: {})
        try:
            ckpt_mod.load_model(path)
        except _Built:
            assert got is not None
        except UserError as exc:
            refused(exc, "w.safetensors")


# ----------------------------------------------------------------------------- gt_depths.npz
NPZ_ARRAYS = st.one_of(
    hnp.arrays(st.sampled_from([np.float32, np.float64, np.uint16, np.int64, np.bool_, np.complex64]),
               hnp.array_shapes(min_dims=0, max_dims=3, max_side=6)),
    hnp.arrays(st.sampled_from(["<U2", "S3", ">f4", "datetime64[D]"]), hnp.array_shapes(max_dims=2, max_side=3)),
    st.lists(hnp.arrays(np.float32, hnp.array_shapes(min_dims=2, max_dims=2, max_side=5)),
             min_size=1, max_size=3).map(lambda maps: _object_array(maps)),
    # one entry per line of the KITTI fixture's test split (3): what the reader serves as GT
    hnp.arrays(st.sampled_from([np.float32, np.uint8, np.float64, "<U2"]),
               st.sampled_from([(3, 4, 5), (3,), (3, 0, 2)])),
    st.lists(st.one_of(hnp.arrays(np.float32, hnp.array_shapes(min_dims=1, max_dims=3, max_side=5)),
                       st.sampled_from([None, "ab", 3, [[1.0, 2.0]], {"a": 1}])),
             min_size=3, max_size=3).map(lambda maps: _object_array(maps)))


def _zip_member(array: np.ndarray, name: str = "data.npy") -> bytes:
    npy, zbuf = io.BytesIO(), io.BytesIO()
    np.save(npy, array, allow_pickle=True)
    with zipfile.ZipFile(zbuf, "w") as zf:
        zf.writestr(name, npy.getvalue())
    return zbuf.getvalue()


def _object_array(maps: list[Any]) -> np.ndarray:
    out = np.empty(len(maps), dtype=object)
    for i, m in enumerate(maps):
        out[i] = m
    return out


NPY_HEADERS = st.one_of(st.text(TRICKY_CHARS + "{}()[]'\":", max_size=40),
                        st.sampled_from(["{'descr': '<f4', 'fortran_order': False, 'shape': (2,)}",
                                         "{'descr': '<f4', 'fortran_order': False, 'shape': (-1,)}",
                                         "{'descr': 'O', 'fortran_order': False, 'shape': (2,)}",
                                         "{'descr': '<f4', 'fortran_order': 1, 'shape': (10**20,)}",
                                         "{'descr': [('a', '<f4', (2**40,))], 'fortran_order': False, "
                                         "'shape': (1,)}",
                                         "(" * 200]))


@st.composite
def npz_files(draw) -> tuple[bytes, np.ndarray | None]:
    """(.npz bytes, the array they hold if left intact)."""
    array = draw(NPZ_ARRAYS)
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=True)
    member = buf.getvalue()
    intact = True
    where = draw(st.sampled_from(["none", "none", "member", "truncate", "header", "zip"]))
    if where == "member":
        pos = draw(st.integers(0, len(member) - 1))
        member = member[:pos] + draw(st.binary(min_size=1, max_size=8)) + member[pos + 1:]
        intact = False
    elif where == "truncate":
        member = member[:draw(st.integers(0, len(member) - 1))]
        intact = False
    elif where == "header":   # a hand-written header dict
        text = draw(NPY_HEADERS)
        head = text.encode("utf-8", "replace")
        member = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(head)) + head + draw(st.binary(max_size=16))
        intact = False
    method = draw(st.sampled_from([zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED]))
    zbuf = io.BytesIO()
    with zipfile.ZipFile(zbuf, "w", method) as zf:
        zf.writestr(draw(st.sampled_from(["data.npy", "data.npy", "other.npy"])), member)
    data = zbuf.getvalue()
    if where == "zip":
        pos = draw(st.integers(0, len(data) - 1))
        data = data[:pos] + draw(st.binary(min_size=1, max_size=4)) + data[pos + 4:]
        intact = False
    return data, (array if intact else None)


def _same(a: Any, b: Any) -> bool:
    """Equal arrays (bit for bit: NaNs too), object arrays element by element."""
    if not isinstance(a, np.ndarray) or not isinstance(b, np.ndarray):
        return type(a) is type(b) and a == b
    if a.dtype == object:
        return b.dtype == object and a.shape == b.shape and all(_same(x, y) for x, y in zip(a.ravel(), b.ravel()))
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@fuzz(80)
@given(npz=npz_files())
@example(npz=(b"PK\x05\x06" + bytes(18), None))
@example(npz=(lambda b: (b, None))(_zip_member(_object_array(["ab", None, 3]))))   # float('ab') in load_depth
def test_gt_depths_npz(npz, kitti_root, tmp_path):
    content, original = npz
    path = tmp_path / "gt_depths.npz"
    path.write_bytes(content)
    array = outcome(lambda: load_npz_array(path, "data", max_bytes=1 << 20), "gt_depths.npz")
    if array is not None:
        assert isinstance(array, np.ndarray) and array.nbytes <= 1 << 20
        if original is not None:
            assert _same(array, original)
    n = outcome(lambda: npz_length(path), "gt_depths.npz")
    if n is not None:
        assert isinstance(n, int) and n >= 0
        if array is not None and array.ndim:
            assert n == len(array)
    if n != 3:
        return
    ds = outcome(lambda: KittiDataset(kitti_root, "test", 16, 32, False, gt="npz", gt_depths=path), "gt_depths.npz")
    for i in range(len(ds) if ds is not None else 0):
        depth = outcome(lambda: ds.load_depth(ds.entries[i]), "gt_depths.npz")
        if depth is not None:
            sample = outcome(lambda: ds[i], "gt_depths.npz")
            if sample is not None:
                assert sample["depth"].ndim == 3 and bool((sample["depth"] >= 0).all())


# ----------------------------------------------------------------------------- ONNX metadata
META_KEYS = ["physdepth_config", "physdepth_input_size", "physdepth_quantization", "physdepth_metric",
             "physdepth_dynamic", "physdepth_name"]
META_TEXT = st.one_of(JSON_VALUE.map(json_text), st.text(max_size=12),
                      st.sampled_from(["{}", "[64, 64]", "[Infinity, 64]", "[1e400, 1]", "[" * 5000, '{"model": 5}',
                                       "1" * 5000, '{"data": {"height": 10}}', "true"]))


@fuzz(40)
@given(meta=st.dictionaries(st.sampled_from(META_KEYS), META_TEXT))
@example(meta={"physdepth_config": "[" * 100_000, "physdepth_input_size": "[64, 64]"})   # RecursionError
@example(meta={"physdepth_config": "{}", "physdepth_input_size": "[Infinity, 64]"})       # int(inf)
def test_onnx_metadata(meta):
    from physdepth.runtime.onnxruntime import read_metadata
    got = outcome(lambda: read_metadata(Path("m.onnx"), meta), "m.onnx")
    if got is not None:
        check_types(got.cfg)
        assert len(got.input_size) == 2 and all(isinstance(v, int) for v in got.input_size)
        assert isinstance(got.metric, bool) and isinstance(got.dynamic, bool) and isinstance(got.precision, str)
