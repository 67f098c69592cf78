"""show: the picture is written, and its heatmap peaks agree with the joints."""
import os

import numpy as np
import pytest

from sgf_jax.data import prepare, show
from sgf_jax.data.sources import SpheresSource
from sgf_jax.data.transforms import Transform, TransformConfig
from sgf_jax.geometry import voxels


def test_heatmap_peaks_within_half_a_cell_of_the_joints():
    src = SpheresSource("train", num_frames=2, width=64, height=48)
    cfg = TransformConfig(pose_grid=16, min_points=8)
    ex = Transform(cfg, src.hand_faces, src.obj_faces)(src[0])
    peaks = show.heatmap_peaks(ex["hm_hand_factors"], cfg.g)
    inside = np.all(np.abs(ex["joints"]) < 1, axis=-1)
    assert np.abs(peaks - voxels.to_grid(ex["joints"], cfg.g))[inside].max() <= 0.5 + 1e-6
    worst, n_in, n_out = show.peak_agreement(ex, cfg.g)  # the picture's figure: the same joints
    assert worst <= 0.5 + 1e-6 and (n_in, n_out) == (inside.sum(), (~inside).sum())
    moved = dict(ex, joints=ex["joints"].copy())
    moved["joints"][np.argmax(inside)] = (1.5, 0.0, 0.0)  # outside the cube, its heatmap where it was
    worst_moved, *counts = show.peak_agreement(moved, cfg.g)  # not 20+ cells off: left out
    assert worst_moved <= worst and counts == [n_in - 1, n_out + 1]


def test_show_cli_writes_png(tmp_path):
    out = tmp_path / "frame.png"
    rc = show.main(["--source", "spheres", "--index", "1", "--out", str(out), "--grid", "16",
                    "--augment", "--arg", "width=64", "--arg", "height=48", "--arg", "num_frames=4"])
    assert rc == 0
    from PIL import Image
    img = np.asarray(Image.open(out))
    assert img.shape[0] > 400 and img.shape[1] > 800 and img.std() > 1  # a drawn figure, not blank
    # an --out that cannot be written: one line naming it, exit status 1, no file
    (tmp_path / "taken.png").mkdir()
    rc = show.main(["--source", "spheres", "--index", "1", "--out", str(tmp_path / "taken.png"), "--grid", "16",
                    "--arg", "width=64", "--arg", "height=48", "--arg", "num_frames=4"])
    assert rc == 1 and sorted(os.listdir(tmp_path)) == ["frame.png", "taken.png"]
    # named before the frame is read (was a traceback for --grid 7, and the temporary file's name
    # for a file in --out's folder's place)
    argv = ["--source", "spheres", "--arg", "width=64", "--arg", "height=48", "--arg", "num_frames=4"]
    for flags, message in [
            (["--index", "4", "--out", str(out)], "error: --index 4: expected 0..3"),
            (["--grid", "7", "--out", str(out)], "error: TransformConfig.pose_grid: expected a positive "
                                                 "even int, got 7 (pose_grid: --grid or the config's"),
            (["--out", str(out / "x.png")], f"error: --out {out / 'x.png'}: {out} is a file, not a folder")]:
        with pytest.raises(SystemExit) as exit_:
            show.main(argv + flags)
        assert str(exit_.value.code).startswith(message), exit_.value.code


def test_show_draws_a_frame_of_a_config_at_its_grid_and_cube(tmp_path, monkeypatch):
    """Without --source, show draws the default config's data (with --config.KEY=VALUE on top) as
    that config trains on it: its source and settings, its PoseNet grid and its cube."""
    from sgf_jax import config as config_lib
    from sgf_jax.data.sources import make_source
    from sgf_jax.training import task

    seen = {}
    real_draw = show.draw

    def draw(frame, example, cfg, *rest, **kw):
        seen.update(frame=frame, cfg=cfg)
        return real_draw(frame, example, cfg, *rest, **kw)
    monkeypatch.setattr(show, "draw", draw)
    overrides = ["--config.data.source=spheres", "--config.data.image_width=64",
                 "--config.data.image_height=48", "--config.data.pose_grid=16",
                 "--config.data.cube_mm=240"]
    assert show.main(["--index", "2", "--out", str(tmp_path / "f.png"), *overrides]) == 0
    config = config_lib.apply_overrides(config_lib.load_config(), overrides)
    want = make_source("spheres", "train", **task.source_kwargs(config, "train"))[2]
    assert seen["cfg"].pose_grid == 16 and seen["cfg"].cube_mm == 240.0
    np.testing.assert_array_equal(seen["frame"]["depth"], want["depth"])
    assert (tmp_path / "f.png").stat().st_size > 10_000


def test_show_draws_a_shards_crop_record(tmp_path, capsys):
    """A prepared shard keeps crop records, not depth images: the first panel shows the record's
    points; the cube is the one the shards were cropped at, whatever --cube-mm says."""
    from sgf_jax.data.sources import ShardSource

    src = SpheresSource("train", num_frames=2, width=64, height=48)
    shard = tmp_path / "train"
    prepare.prepare(src, shard, cfg=TransformConfig(cube_mm=250.0, min_points=8), progress=False,
                    meta={"split": "train"})
    out = tmp_path / "record.png"
    assert show.main(["--source", "shards", "--arg", f"path={shard}", "--index", "1",
                      "--grid", "16", "--cube-mm", "200", "--out", str(out)]) == 0
    assert "the shards were cropped at 250 mm; using that" in capsys.readouterr().out
    from PIL import Image
    assert np.asarray(Image.open(out)).std() > 1
    records = ShardSource("train", path=str(shard))
    cfg = TransformConfig(pose_grid=16, cube_mm=250.0)
    example = Transform(cfg, records.hand_faces, records.obj_faces, "crop")(records[1])
    fig = show.draw(records[1], example, cfg, records.hand_faces, records.obj_faces)
    assert fig.axes[0].get_title().startswith(f"crop record: {len(records[1]['points_q'])} points")


def test_show_and_prepare_name_a_bad_source_or_folder_in_one_line(tmp_path):
    cases = [(["--source", "nope"], "error: data source 'nope': unknown; known: ["),
             (["--source", "ho3d_v3"], "error: HO-3D: no root folder given"),
             (["--source", "dexycb_s1", "--arg", f"root={tmp_path / 'none'}"],
              f"error: DexYCB root {tmp_path / 'none'} not found")]
    for args, msg in cases:
        for cli in (show, prepare):
            with pytest.raises(SystemExit) as exit_:
                cli.main([*args, "--out", str(tmp_path / "out")])
            assert str(exit_.value.code).startswith(msg), (cli.__name__, exit_.value.code)
    assert not (tmp_path / "out").exists()
