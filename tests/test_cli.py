"""End to end through the CLI: train a few steps, resume, evaluate, predict, and bad input."""
import json

import numpy as np
import pytest
import torch
from PIL import Image

from physdepth.cli import main

SMALL = ["--height", "64", "--width", "128", "--batch-size", "2", "--no-progress",
         "data.num_workers=0", "train.checkpoint_every=2", "data.train_samples=8",
         "data.val_samples=2", "data.test_samples=2", "train.predictions_to_write=1"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "r"
    assert main(["train", "--max-steps", "4", "--out", str(out), *SMALL]) == 0
    return out


def test_train_writes_weights_metrics_and_predictions(run_dir):
    assert (run_dir / "model.safetensors").is_file()
    assert (run_dir / "checkpoints" / "last.ckpt").is_file()
    assert (run_dir / "config.yaml").is_file()
    metrics = json.loads((run_dir / "metrics.json").read_text())
    # The test metrics are Monodepth2's, computed here in NumPy from the saved model's own
    # predictions on the same test images, under the protocol the file names.
    import torch.nn.functional as F

    from numpy_reference import reference_metrics
    from physdepth.data.registry import build_dataset
    from physdepth.runtime.load import load
    proto, predictor = metrics["protocol"], load(run_dir)
    dataset = build_dataset("synth:night", "test", 64, 128, with_sources=False, num_samples=2)
    assert metrics["count"] == len(metrics["per_image"]) == 2
    for i, row in enumerate(metrics["per_image"]):
        sample = dataset[i]
        gt = sample["depth"][0].numpy()
        pred = F.interpolate(predictor(sample["image"][None]), size=gt.shape, mode="bilinear",
                             align_corners=False)[0, 0].numpy()
        ref = reference_metrics(pred, gt, proto["min_depth"], proto["max_depth"], proto.get("crop"))
        assert row["name"] == sample["name"]
        assert row["abs_rel"] == pytest.approx(ref["abs_rel"], rel=1e-4)
        assert row["a1"] == pytest.approx(ref["a1"], abs=1e-6)
    assert list((run_dir / "predictions").glob("*.png"))
    assert (run_dir / "logs" / "metrics.csv").is_file()
    # Validation logs the spread of its depth maps (what the collapse warning reads).
    assert "val/log_depth_std" in (run_dir / "logs" / "metrics.csv").read_text().splitlines()[0]


def test_metrics_json_names_the_code_read_before_training(tmp_path, monkeypatch):
    """A checkout that moves while a run trains (a worktree switched to another commit) must
    not relabel the run: metrics.json names the code as it was when training began."""
    import physdepth.training.module as module
    from physdepth.training import reproducibility
    checkout = {"commit": "a" * 40, "dirty": False}
    real_fit = module.fit

    def fit_then_switch(*args, **kwargs):           # the worktree moves on while the run trains
        weights = real_fit(*args, **kwargs)
        checkout.update(commit="b" * 40, dirty=True)
        return weights

    monkeypatch.setattr(reproducibility, "git_state", lambda path=None: dict(checkout))
    monkeypatch.setattr(module, "fit", fit_then_switch)
    out = tmp_path / "r"
    assert main(["train", "--max-steps", "1", "--out", str(out), *SMALL]) == 0
    assert json.loads((out / "metrics.json").read_text())["run"]["git"] == {"commit": "a" * 40, "dirty": False}


def test_flat_map_message_names_the_collapse():
    from physdepth.training.module import flat_map_message
    assert flat_map_message(0.4, 12.0, 0.1, 80.0) is None            # a structured map
    assert "80 m ceiling" in flat_map_message(0.4, 79.5, 0.1, 80.0)  # structured but saturated
    assert "0.1 m floor" in flat_map_message(0.3, 0.1, 0.1, 80.0)
    flat = flat_map_message(0.01, 10.0, 0.1, 80.0)
    assert "flat map" in flat and "ceiling" not in flat and "train.seed" in flat


def test_resume_continues_from_the_checkpoint(run_dir, monkeypatch):
    """--resume starts where the checkpoint stopped: at its step, with its weights and optimizer
    state, the data stream skipping what was seen, then runs on to the new step count."""
    import copy

    import physdepth.training.module as train_mod
    saved = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert saved["global_step"] == 4
    at_start = {}

    def on_train_start(self):
        at_start.update(step=self.global_step, resume_step=self.resume_step,
                        weights={k: v.detach().clone() for k, v in self.state_dict().items()},
                        optimizer=copy.deepcopy(self.trainer.optimizers[0].state_dict()))

    monkeypatch.setattr(train_mod.PhysDepthModule, "on_train_start", on_train_start, raising=False)
    assert main(["train", "--resume", "--max-steps", "6", "--out", str(run_dir), "--no-eval", *SMALL]) == 0
    assert at_start["step"] == 4 and at_start["resume_step"] == 4
    assert at_start["weights"].keys() == saved["state_dict"].keys()
    assert all(torch.equal(at_start["weights"][k], v) for k, v in saved["state_dict"].items())
    saved_opt, opt = saved["optimizer_states"][0]["state"], at_start["optimizer"]["state"]
    assert saved_opt and saved_opt.keys() == opt.keys()
    for i in saved_opt:
        assert float(opt[i]["step"]) == float(saved_opt[i]["step"]) > 0, i
        assert torch.equal(opt[i]["exp_avg"], saved_opt[i]["exp_avg"]), i
        assert torch.equal(opt[i]["exp_avg_sq"], saved_opt[i]["exp_avg_sq"]), i
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == 6
    assert not all(torch.equal(ckpt["state_dict"][k], v) for k, v in saved["state_dict"].items())


def test_train_refuses_to_overwrite_without_resume(run_dir, capsys):
    assert main(["train", "--max-steps", "2", "--out", str(run_dir), *SMALL]) == 2
    assert "pass --resume" in capsys.readouterr().err


def test_evaluate_prints_protocol_and_writes_json(run_dir, tmp_path, capsys):
    """The table, the JSON and an independent NumPy computation agree on the numbers."""
    import torch.nn.functional as F

    from numpy_reference import reference_metrics
    from physdepth.data.registry import build_dataset
    from physdepth.evaluation.metrics import METRIC_NAMES
    from physdepth.runtime.load import load
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--checkpoint", str(run_dir), "--data", "synth:night", "--json", str(out),
                 "--max-depth", "50", "--max-images", "3", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "median scaling per image; depth 0.001-50 m" in text
    data = json.loads(out.read_text())
    assert data["protocol"]["max_depth"] == 50 and data["count"] == 3
    # the table's "all" row prints the JSON means (4 decimals)
    row = next(line.split() for line in text.splitlines() if line.startswith("all "))
    assert int(row[1]) == 3
    for name, printed in zip(METRIC_NAMES, row[2:]):
        assert float(printed) == pytest.approx(data["mean"][name], abs=6e-5)
    # the JSON equals Monodepth2's metrics computed here from the model's own predictions
    predictor = load(run_dir)
    dataset = build_dataset("synth:night", "test", 64, 128, with_sources=False)
    refs = []
    for i in range(3):
        sample = dataset[i]
        gt = sample["depth"][0].numpy()
        pred = F.interpolate(predictor(sample["image"][None]), size=gt.shape, mode="bilinear",
                             align_corners=False)[0, 0].numpy()
        refs.append(reference_metrics(pred, gt, 1e-3, 50.0, None))
        assert data["per_image"][i]["name"] == sample["name"]
        assert data["per_image"][i]["abs_rel"] == pytest.approx(refs[-1]["abs_rel"], rel=1e-4)
    for name in METRIC_NAMES:
        assert data["mean"][name] == pytest.approx(np.mean([r[name] for r in refs]), rel=1e-4, abs=1e-6)


def test_predict_images_folder_and_video(run_dir, tmp_path, capsys):
    import cv2
    rng = np.random.default_rng(0)
    img = (rng.random((50, 70, 3)) * 255).astype(np.uint8)
    Image.fromarray(img).save(tmp_path / "a.png")
    folder = tmp_path / "folder"
    folder.mkdir()
    Image.fromarray(img).convert("L").save(folder / "gray.png")
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for _ in range(3):
        writer.write(np.ascontiguousarray(img[:48, :64, ::-1]))
    writer.release()
    out = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(run_dir), str(tmp_path / "a.png"), str(folder),
                 str(video), "--out", str(out), "--ply"]) == 0
    depth = np.load(out / "a_depth.npy")
    assert depth.shape == (50, 70) and depth.dtype == np.float32 and np.isfinite(depth).all()
    d16 = np.asarray(Image.open(out / "a_depth16.png"))
    assert np.allclose(d16 / 256.0, depth, atol=1 / 256)
    assert (out / "folder" / "gray_depth.png").is_file()
    assert len(list((out / "clip").glob("*_depth.npy"))) == 3
    assert (out / "a.ply").read_bytes().startswith(b"ply")
    assert "depth is" in capsys.readouterr().out


def test_bare_command_prints_help_and_exits_0(tmp_path, monkeypatch, capsys):
    """`physdepth` alone prints the help (like git / pip), it does not start a training."""
    import physdepth.training.module as train_mod
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(train_mod, "fit", lambda *a, **k: pytest.fail("a bare `physdepth` started training"))
    assert main([]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: physdepth") and "train" in out and "evaluate" in out
    assert not any(tmp_path.iterdir())                  # nothing written (no runs/physdepth)


@pytest.mark.parametrize("argv, needle", [
    (["train", "--preset", "huge"], "unknown preset 'huge'"),
    (["train", "--data", "mars:rocks"], "unknown data kind 'mars'"),
    (["train", "--data", "folder:/does/not/exist"], "does not exist"),
    (["train", "loss.rca=lots"], "expected a number"),
])
def test_user_errors_are_one_line(argv, needle, capsys, tmp_path):
    assert main([*argv, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def test_predict_bad_inputs(run_dir, tmp_path, capsys):
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    badvideo = tmp_path / "bad.mp4"
    badvideo.write_bytes(b"nope" * 100)
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(1)}}, foreign)
    cases = [
        (["predict", "--checkpoint", str(run_dir), str(tmp_path / "missing.png"), "--out", str(tmp_path / "o1")], "missing.png"),
        (["predict", "--checkpoint", str(run_dir), str(broken), "--out", str(tmp_path / "o2")], "cannot decode image"),
        (["predict", "--checkpoint", str(run_dir), str(badvideo), "--out", str(tmp_path / "o3")], "cannot decode video"),
        (["predict", "--checkpoint", str(foreign), str(broken), "--out", str(tmp_path / "o4")], "not a PhysDepth checkpoint"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, err
        assert not any(p.is_file() for p in (tmp_path / argv[-1]).rglob("*")) if (tmp_path / argv[-1]).exists() else True
