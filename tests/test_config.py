"""Config files, variants, overrides, unknown keys, typed views and durations."""

import dataclasses

import pytest

from sgf_jax import config as config_lib


def test_every_config_and_variant_loads():
    for spec in ["configs/synth.py", "configs/synth.py:paper", "configs/synth.py:paper,no_gcn",
                 "configs/ho3d_v3.py", "configs/ho3d_v2.py:hand_only", "configs/dexycb_s1.py:no_refine"]:
        c = config_lib.load_config(spec)
        assert config_lib.durations(c).total > 0
    tiny = config_lib.load_config("configs/synth.py")
    assert (tiny.data.pose_grid, tiny.data.shape_grid) == (32, 16)
    paper = config_lib.load_config("configs/ho3d_v3.py")
    assert (paper.data.pose_grid, paper.data.shape_grid, paper.data.cube_mm) == (88, 44, 200.0)
    assert paper.optim.lr == 1e-3 and paper.model.shape.refine and paper.data.sphere_level == 4
    assert not config_lib.load_config("configs/synth.py:paper,no_gcn").model.shape.use_gcn
    assert config_lib.load_config("configs/ho3d_v2.py:contact").loss.contact > 0


def test_overrides_use_the_field_types():
    c, flags = config_lib.parse_argv(["--config", "configs/synth.py:tiny", "--config.train.pose_steps=7",
                                      "--config.optim.lr=3e-4", "--config.data.augment=false",
                                      "--config.train.stages=pose", "--workdir=/tmp/w"])
    assert c.train.pose_steps == 7 and isinstance(c.train.pose_steps, int)
    assert c.optim.lr == 3e-4 and c.data.augment is False and c.train.stages == ("pose",)
    assert flags == {"workdir": "/tmp/w"}
    with pytest.raises(config_lib.ConfigError, match="expected an integer like the default"):
        config_lib.apply_overrides(c, ["train.pose_steps=many"])


def test_unknown_key_lists_the_valid_ones():
    c = config_lib.load_config("configs/synth.py")
    with pytest.raises(config_lib.ConfigError) as err:
        config_lib.apply_overrides(c, ["--config.train.stepz=100"])
    msg = str(err.value)
    assert "train.stepz" in msg and "pose_steps" in msg and "checkpoint_every" in msg
    with pytest.raises(config_lib.ConfigError, match="valid keys: .*data"):
        config_lib.apply_overrides(c, ["nosuch.key=1"])
    with pytest.raises(AttributeError):  # locked: code cannot add keys silently either
        c.train.new_key = 1


def test_an_unknown_variant_or_ablation_names_the_file_and_the_valid_ones():
    with pytest.raises(config_lib.ConfigError, match=r"configs/synth.py: unknown variant 'tinyy' "
                                                     r"\(valid: tiny, paper"):
        config_lib.load_config("configs/synth.py:tinyy")
    with pytest.raises(config_lib.ConfigError,
                       match=r"configs/ho3d_v3.py: unknown ablation 'nogcn'; valid: .*'no_gcn'"):
        config_lib.load_config("configs/ho3d_v3.py:nogcn")


def test_view_builds_frozen_dataclasses_and_rejects_unknown_fields():
    @dataclasses.dataclass(frozen=True)
    class Inner:
        a: int = 1

    @dataclasses.dataclass(frozen=True)
    class Outer:
        grid: int = 8
        sizes: tuple = ()
        inner: Inner = Inner()

    c = config_lib.ConfigDict({"sizes": [1, 2]})
    v = config_lib.view(Outer, c, grid=16)
    assert v == Outer(grid=16, sizes=(1, 2))
    with pytest.raises(config_lib.ConfigError, match="unknown setting.*'bogus'.*valid"):
        config_lib.view(Outer, config_lib.ConfigDict({"bogus": 1}))


def test_durations_convert_epochs_in_one_place():
    c = config_lib.load_config("configs/synth.py")
    config_lib.apply_overrides(c, ["train.duration_unit=epochs", "train.pose_steps=2",
                                   "train.shape_steps=1", "data.num_train=40", "data.batch_size=4"])
    d = config_lib.durations(c)
    assert d.stages == (("pose", 20), ("shape", 10)) and d.total == 30
    assert d.stage_at(19)[0] == "pose" and d.stage_at(20) == ("shape", 20, 30)
    config_lib.apply_overrides(c, ["train.stages=pose,bogus"])
    with pytest.raises(config_lib.ConfigError, match="unknown stage"):
        config_lib.durations(c)


def test_a_saved_config_reads_over_the_current_defaults(caplog):
    """An older run's config.json (a key added since missing, a key removed since present, tuples
    saved as JSON lists) reads as that config file's current defaults with every saved value kept."""
    import json
    import logging

    c = config_lib.load_config("configs/synth.py:paper")
    with c.unlocked():
        c.config_spec = "configs/synth.py:paper"
        c.train.pose_steps = 123
    saved = json.loads(c.to_json())
    del saved["data"]["object_rotation"]
    saved["data"]["old_knob"] = 3
    with caplog.at_level(logging.INFO, logger="sgf_jax.config"):
        r = config_lib.from_saved(saved, "run/config.json")
    assert r.data.object_rotation == "uniform" and "old_knob" not in r.data
    assert r.train.pose_steps == 123 and r.train.stages == ("pose", "shape")
    assert r.data.pose_grid == 88  # the paper variant's, not the tiny default's
    assert "data.object_rotation" in caplog.text and "data.old_knob" in caplog.text
    assert "run/config.json" in caplog.text
    # a config file that is gone: the shared defaults fill the gaps, and the log says so
    saved["config_spec"] = "configs/gone.py:tiny"
    with caplog.at_level(logging.WARNING, logger="sgf_jax.config"):
        r = config_lib.from_saved(saved)
    assert r.data.object_rotation == "uniform" and r.train.pose_steps == 123
    assert "configs/gone.py:tiny" in caplog.text
    saved["config_spec"] = "configs/synth.py:no_such_size"  # the file's get_config refuses it
    assert config_lib.from_saved(saved).train.pose_steps == 123
    assert "no_such_size" in caplog.text
    with pytest.raises(ValueError, match="run/config.json: expected a JSON object"):
        config_lib.from_saved([], "run/config.json")


def test_a_saved_config_without_configs_beside_the_package_is_used_as_saved(tmp_path, monkeypatch,
                                                                             caplog):
    monkeypatch.setattr(config_lib, "REPO_CONFIGS", tmp_path / "configs")  # an installed wheel's view
    monkeypatch.chdir(tmp_path)
    with caplog.at_level("WARNING", logger="sgf_jax.config"):
        r = config_lib.from_saved({"config_spec": "configs/synth.py:tiny", "data": {"batch_size": 4}},
                                  "run/config.json")
    assert r.to_dict() == {"config_spec": "configs/synth.py:tiny", "data": {"batch_size": 4}}
    assert "using it as saved" in caplog.text
