"""The evaluation accumulator (per-example errors in mm -> cm), its table, config resolution."""
import json
import os
import re
import types

import numpy as np
import pytest

from sgf_jax.evaluate import runner


def _batch(b=3, vh=5, vo=4, g=4):
    rng = np.random.default_rng(0)
    vox = np.zeros((b, g, g, g, 2), np.float32)
    vox[:, :2] = 1
    return {"hand_verts": rng.uniform(-0.5, 0.5, (b, vh, 3)), "obj_verts": rng.uniform(-0.5, 0.5, (b, vo, 3)),
            "joints": rng.uniform(-0.5, 0.5, (b, 21, 3)), "corners": rng.uniform(-0.5, 0.5, (b, 8, 3)),
            "center": np.tile([0.0, 0.0, 500.0], (b, 1)), "cube": np.full((b,), 200.0),
            "obj_id": np.array([1, 2, 1]), "has_hand": np.array([True, True, False]), "vox": vox,
            "frame_id": np.arange(b)}


def test_accumulator_units_and_masks():
    batch = _batch()
    shift = np.array([0.1, 0.0, 0.0])  # 0.1 cube units = 10 mm = 1 cm at cube 200 mm
    pred = {"hand_verts": batch["hand_verts"] + shift, "hand_joints": batch["joints"] + 2 * shift,
            "hand_joints_posenet": batch["joints"], "obj_verts": batch["obj_verts"] + 3 * shift,
            "obj_corners": batch["corners"], "voxel_probs": batch["vox"] * 0.9}
    pred["obj_verts"][0] += shift  # object 1 (frames 0, 2): 4 and 3 cm; object 2: 3 cm
    acc = runner.Accumulator({1: "mug"})
    acc.add(batch, pred)
    s = acc.summary()
    assert s["hand_v_err_cm"] == pytest.approx(1.0)
    assert s["hand_j_err_cm"] == pytest.approx(2.0)
    assert s["hand_j_err_posenet_cm"] == pytest.approx(0.0)
    assert s["obj_v_err_cm"] == pytest.approx((4 + 3 + 3) / 3)
    assert s["obj_v_err_cm_per_object"] == pytest.approx({"mug": 3.5, "2": 3.0})
    assert 0 < s["obj_chamfer_cm"] <= s["obj_v_err_cm"] + 1e-9  # nearest points: never farther
    acc = runner.Accumulator()
    acc.add(batch, {"obj_verts": batch["obj_verts"][:, ::-1]})  # the same surface, order reversed
    assert acc.summary()["obj_chamfer_cm"] == pytest.approx(0.0, abs=1e-9)
    assert acc.summary()["obj_v_err_cm"] > 1.0
    assert s["voxel_iou_hand"] == 1.0 and s["voxel_iou_obj"] == 1.0
    assert s["num_frames"] == 3 and s["num_frames_with_hand"] == 2
    table = runner.format_table(s)
    assert "hand J err, PoseNet (cm)" in table and "object V err, mug (cm)" in table


def test_corner_error_up_to_the_box_half_turns():
    """A prediction that is the ground-truth box half-turned about its long axis: the corner error
    counts it, the symmetric one does not."""
    import itertools
    batch = _batch(b=2)
    box = np.array(list(itertools.product((-1, 1), repeat=3))) * [0.4, 0.2, 0.1]
    batch["corners"] = np.stack([box, box + 0.05])
    pred = {"obj_corners": batch["corners"] * [1, -1, -1] + [[[0, 0, 0]], [[0, 0.1, 0.1]]]}  # turn about x
    acc = runner.Accumulator()
    acc.add(batch, pred)
    s = acc.summary()
    assert s["obj_corner_err_cm"] > 2.0
    assert s["obj_corner_err_sym_cm"] == pytest.approx(0.0, abs=1e-6)
    assert s["obj_corners_outside"] == 0.0
    batch["corners"][1, :4, 0] -= 1.0  # 4 of frame 1's 8 corners leave the cube
    acc.add(batch, pred)
    assert acc.summary()["obj_corners_outside"] == pytest.approx((0 + 0 + 0 + 0.5) / 4)
    assert "up to box half turns" in runner.format_table(s)


def test_to_mm_uses_each_example_center_and_cube():
    x = np.zeros((2, 1, 3)) + [1.0, 0, 0]
    out = runner.to_mm(x, np.array([[0, 0, 500.0], [10, 0, 0]]), np.array([200.0, 100.0]))
    np.testing.assert_allclose(out[:, 0], [[100, 0, 500], [60, 0, 0]])


def test_resolve_config_from_workdir_and_overrides(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"data": {"val_split": "val", "batch_size": 4}}))
    c = runner.resolve_config(str(tmp_path), None, ["--config.data.batch_size=2"])
    assert c.data.batch_size == 2 and c.data.val_split == "val"
    with pytest.raises(ValueError, match="unrecognised"):
        runner.resolve_config(str(tmp_path), None, ["--bogus"])
    with pytest.raises(Exception, match="unknown config key"):
        runner.resolve_config(str(tmp_path), None, ["--config.data.nope=1"])


@pytest.mark.parametrize("flags, message", [
    (dict(batch_size=0), "--batch-size must be a positive integer, got 0"),
    (dict(max_batches=-1), "--max-batches must be a positive integer (leave it out for the whole "
                           "split), got -1"),
    (dict(picture_rows=-2), "--picture-rows must be >= 0, got -2"),
])
def test_evaluation_flags_out_of_range_are_named(flags, message):
    """--max-batches -1 evaluated no frame and printed an empty table with exit status 0."""
    with pytest.raises(ValueError, match=re.escape(message)):
        runner.EvalSettings(**flags)


def test_dexycb_image_ids_unmirror_left_hands():
    from types import SimpleNamespace
    src = SimpleNamespace(settings=SimpleNamespace(left_hands="mirror", serials=tuple(range(8))),
                          serials=list("abcdefgh"), sequences=[{"side": "right"}, {"side": "left"}],
                          mapping=np.array([[0, 0, 0], [1, 0, 0]]))
    j = np.ones((21, 3))
    out = runner.dexycb_image_joints(src, {0: (j, None, None), 1: (j, None, None)})
    np.testing.assert_array_equal(out[0][0], [1, 1, 1])
    np.testing.assert_array_equal(out[1][0], [-1, 1, 1])
    src.settings.left_hands = "skip"
    with pytest.raises(ValueError, match="toolkit's image id"):
        runner.dexycb_image_joints(src, {})


def test_missing_metrics_are_null_in_json_and_na_in_the_table():
    import json

    from sgf_jax.evaluate import runner
    summary = {"hand_v_err_cm": float("nan"), "obj_v_err_cm": 2.5,
               "obj_v_err_cm_per_object": {"mug": float("nan")}, "num_frames": 2,
               "num_frames_with_hand": 0}
    text = json.dumps(runner.json_safe(summary), allow_nan=False)  # strict JSON
    assert json.loads(text) == {"hand_v_err_cm": None, "obj_v_err_cm": 2.5,
                                "obj_v_err_cm_per_object": {"mug": None}, "num_frames": 2,
                                "num_frames_with_hand": 0}
    table = runner.format_table(summary)
    assert "n/a" in table and "2.500" in table


def test_check_meshes_names_the_part_that_differs():
    from sgf_jax.geometry.icosphere import icosphere

    hand_faces, obj_faces = icosphere(1)[1], icosphere(2)[1]
    assets = {"hand_faces": hand_faces, "obj_faces": obj_faces}
    src = types.SimpleNamespace(hand_faces=hand_faces[:, ::-1], obj_faces=obj_faces)  # winding: same size
    runner.check_meshes(assets, src, "synth:val")
    src.obj_faces = icosphere(3)[1]
    with pytest.raises(ValueError, match=r"object mesh \(162 vertices, 320 faces\).*synth:val "
                                         r"\(642 vertices, 1280 faces\).*data.sphere_level"):
        runner.check_meshes(assets, src, "synth:val")
    src.obj_faces, src.hand_faces = obj_faces, icosphere(2)[1]
    with pytest.raises(ValueError, match="hand mesh"):
        runner.check_meshes(assets, src, "synth:val")


def test_ho3d_submission_predicts_every_evaluation_frame(tmp_path, monkeypatch):
    """End to end on the HO-3D fixture tree: a checkpoint as the loop writes it (random tiny
    model) -> `evaluate --ho3d-submission` on the 'evaluation' split -> pred.json / pred.zip with
    one prediction per evaluation.txt frame, in the official layout. A frame whose depth is all
    missing (an empty crop) is still predicted (on_empty 'keep' for submissions) and counted."""
    import zipfile

    import jax
    from sgf_jax import config as config_lib
    from sgf_jax.data import fixtures as fx
    from sgf_jax.data.ycb import YcbSettings
    from sgf_jax.io.images import write_ho3d_depth
    from sgf_jax.training import checkpointing, task as task_lib

    mano = str(tmp_path / "mano")
    fx.write_fake_mano(mano)
    root = str(tmp_path / "HO3D_v3")
    fx.write_ho3d_tree(root, mano, version=3)
    from sgf_jax.models import cpu_kernels
    cpu_kernels.load()  # from the usual cache, before the object cache moves: else built again, ~20 s
    monkeypatch.setenv("SGF_JAX_CACHE", str(tmp_path / "cache"))
    from sgf_jax.data import ycb
    from sgf_jax.objects import approximation
    fx.store_box_approximation(str(tmp_path / "YCB_Video_Models" / "models"), ycb.default_cache_dir(), level=1)

    def no_registration(*args, **kwargs):  # 2000 iterations: the test took 89 s with it, 52 s without
        raise AssertionError("the fixture box was registered again: its cached approximation was missed")

    monkeypatch.setattr(approximation, "register", no_registration)
    with open(os.path.join(root, "evaluation.txt")) as f:
        names = [line.strip() for line in f if line.strip()]
    seq, frame = names[-1].split("/")
    write_ho3d_depth(os.path.join(root, "evaluation", seq, "depth", frame + ".png"),
                     np.zeros((480, 640), np.float32))  # no depth at all: an empty crop
    config = config_lib.load_config("configs/ho3d_v3.py")
    iters = YcbSettings(models_dir="").iters  # the cached fixture approximation's key
    config_lib.apply_overrides(config, [
        f"data.root={root}", f"data.mano_path={mano}/MANO_RIGHT.pkl", "data.pose_grid=16",
        "data.shape_grid=8", "data.sphere_level=1", f"data.sphere_iters={iters}",
        "data.valid_every=2", "data.batch_size=2", "data.workers=0", "model.posenet.width=0.25",
        "model.voxelnet.width=0.25", "model.graformer.hidden=16", "model.graformer.num_layers=1",
        "model.shape.fv_features=8", "model.shape.shape_features=8", "model.shape.refine=false"])
    task = task_lib.build_task(config)
    variables = jax.device_get(jax.jit(task.init)(jax.random.PRNGKey(0), task.example_batch(1)))
    work = tmp_path / "run"
    ckpt = checkpointing.Checkpointer(work)
    ckpt.save(1, {"step": np.int32(1), **variables}, None,
              {"stage": "shape", "step": 1, "config": config.to_dict()}, assets=task.model_assets)
    ckpt.close()

    def no_training_source(config):  # evaluate rebuilds the model from the checkpoint's meshes
        raise AssertionError("evaluate opened the training source")

    monkeypatch.setattr(task_lib, "build_task", no_training_source)
    out = tmp_path / "submission"
    summary = runner.run(None, str(work), runner.EvalSettings(
        split="evaluation", batch_size=2, ho3d_submission=str(out)))
    assert summary["num_frames"] == len(names) and summary["frames_with_few_points"] == 1
    assert summary["frames_skipped"] == 0
    from sgf_jax.data.ycb import YCB_CLASSES  # per-object rows are named by the YCB class
    assert summary["obj_v_err_cm_per_object"] and set(summary["obj_v_err_cm_per_object"]) <= set(YCB_CLASSES.values())
    xyz, verts = json.load(open(out / "pred.json"))
    assert len(xyz) == len(verts) == len(names)
    assert np.asarray(xyz).shape[1:] == (21, 3) and np.asarray(verts).shape[1:] == (778, 3)
    assert np.all(np.asarray(xyz)[..., 2] < 0)  # metres, OpenGL: in front of the camera at z < 0
    assert zipfile.ZipFile(out / "pred.zip").namelist() == ["pred.json"]
    assert "frames with < min_points in the crop" in runner.format_table(summary)


def test_entry_point_restarts_with_transparent_huge_pages_first(tmp_path, monkeypatch):
    """python -m sgf_jax.evaluate calls runtime.reexec_with_thp before anything else, as training
    does (the restart itself: tests/test_runtime.py), then runs main: here a missing workdir, exit 2."""
    import runpy
    import sys

    from sgf_jax import runtime
    calls = []
    monkeypatch.setattr(runtime, "reexec_with_thp", lambda: calls.append("thp"))
    monkeypatch.setattr(sys, "argv", ["sgf_jax.evaluate", "--workdir", str(tmp_path / "missing")])
    # as `python -m` meets it: not imported yet (another test of this worker may have imported it,
    # and runpy warns that a module run as __main__ is in sys.modules already)
    monkeypatch.delitem(sys.modules, "sgf_jax.evaluate.__main__", raising=False)
    with pytest.raises(SystemExit) as exit_:
        runpy.run_module("sgf_jax.evaluate", run_name="__main__")
    assert len(calls) == 1 and exit_.value.code == 2


def test_a_posenet_only_run_is_evaluated_on_its_joints_and_corners(tmp_path, capsys):
    """A train.stages=pose checkpoint (PoseNet's variables only): evaluate reports PoseNet's
    joint and corner errors and draws them; export and an HO-3D submission say what is missing."""
    from sgf_jax import export
    from sgf_jax.evaluate import __main__ as evaluate_main
    from sgf_jax.training import loop
    from tests.conftest import spheres_config

    work = tmp_path / "pose"
    loop.train_and_evaluate(spheres_config("train.stages=pose", "train.pose_steps=1",
                                           "eval.num_batches=0"), work)
    assert evaluate_main.main(["--workdir", str(work), "--max-batches", "1"]) == 0
    out = capsys.readouterr().out
    summary = json.loads(out.strip().splitlines()[-1])
    assert sorted(k for k in summary if k.endswith("_cm")) == [
        "hand_j_err_posenet_cm", "obj_corner_err_cm", "obj_corner_err_sym_cm"]
    assert np.isfinite(summary["hand_j_err_posenet_cm"]) and summary["num_frames"] == 2
    assert (work / "eval_val.png").stat().st_size > 10_000
    assert export.main(["--workdir", str(work), "--out", str(tmp_path / "art")]) == 2
    with pytest.raises(ValueError, match="--ho3d-submission needs hand meshes, and the checkpoint"):
        runner.run(runner.resolve_config(str(work), None, []), str(work),
                   runner.EvalSettings(split="val", ho3d_submission=str(tmp_path / "sub")))
    assert "holds PoseNet only (a train.stages=pose run) and an artifact predicts meshes" in \
        capsys.readouterr().err
    assert not (tmp_path / "art").exists() and not (tmp_path / "sub").exists()
