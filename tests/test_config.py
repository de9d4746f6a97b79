import pytest

from physdepth.config import (DEFAULT_PRESET, PRESETS, Config, ConfigError, apply_overrides,
                              apply_preset, config_from_dict, load_config)


def test_yaml_round_trip(tmp_path):
    cfg = Config()
    cfg.loss.rca = 0.5
    cfg.model.decoder_channels = [8, 16, 32, 64, 128]
    path = tmp_path / "c.yaml"
    path.write_text(cfg.to_yaml())
    back = load_config(path)
    assert back == cfg


def test_presets_apply_and_unknown_refused():
    for name in PRESETS:
        cfg = apply_preset(Config(), name)
        assert cfg.model.preset == name and cfg.model.encoder == PRESETS[name]["encoder"]
    with pytest.raises(ConfigError, match="unknown preset 'huge'"):
        apply_preset(Config(), "huge")


def test_default_config_is_the_default_preset():
    # A bare Config() and `--preset lite` must build the same network.
    model = Config().model
    assert model.preset == DEFAULT_PRESET == "lite"
    assert {k: getattr(model, k) for k in PRESETS[DEFAULT_PRESET]} == PRESETS[DEFAULT_PRESET]
    assert apply_preset(Config(), DEFAULT_PRESET) == Config()


def test_overrides_are_typed():
    cfg = apply_overrides(Config(), ["loss.rca=0", "train.lr=1e-3", "model.use_ppm=false", "data.height=64",
                                     "model.preset=vitb16"])
    assert cfg.loss.rca == 0.0 and isinstance(cfg.loss.rca, float) and cfg.train.lr == 1e-3
    assert cfg.model.use_ppm is False and cfg.data.height == 64
    assert cfg.model.neck_dim == 1024


@pytest.mark.parametrize("bad, message", [
    (["loss.nope=1"], "unknown key 'nope'"),
    (["data.height=tall"], "expected an integer"),
    (["model.use_ppm=3"], "expected true/false"),
    (["rca=1"], "expected section.key=value"),
    (["optim.lr=1"], "unknown section"),
])
def test_bad_overrides_refused(bad, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(Config(), bad)


def test_bad_files_refused(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="unknown section 'extra'"):
        config_from_dict({"extra": {}})
