"""The real task (HandObjectNet + grain pipeline) behind the loop: typed views for every config
variant, and a short run of both stages on the analytic 'spheres' source at grid 16 / 8."""

import jax
import jax.numpy as jnp
import pytest

from sgf_jax import config as config_lib
from sgf_jax.training import task as task_lib
from sgf_jax.training.metrics import read_metrics

VARIANTS = ["configs/synth.py", "configs/synth.py:paper"] + [
    f"configs/ho3d_v3.py:{v}" for v in ("full", "no_vd", "no_fv", "no_voxel_shape", "no_gcn",
                                         "no_transformer", "hand_only", "no_refine", "contact")]


@pytest.mark.parametrize("spec", VARIANTS)
def test_every_variant_gives_valid_model_and_data_settings(spec):
    config = config_lib.load_config(spec)
    cfg = task_lib.model_config(config)
    assert cfg.posenet.grid == config.data.pose_grid and cfg.shape.grid == config.data.shape_grid
    assert cfg.posenet.dtype == cfg.shape.graformer.dtype == config.model.dtype
    dcfg, tcfg = task_lib.data_configs(config, "train", config.data.batch_size, train=True)
    assert tcfg.augment and dcfg.batch_size == config.data.batch_size
    if spec.endswith("no_gcn"):
        assert not cfg.shape.graformer_cfg.use_gcn
    if spec.endswith("hand_only"):
        assert cfg.shape.hand_only and not cfg.shape.refine


def test_a_restarted_training_stream_draws_its_own_order_and_augmentation():
    """data_configs' ``stream`` (a stream restarted at that step: train.on_data_mismatch=restart)
    changes the sampler's and the augmentation's seed, not the source's (the synthetic frames
    stay the run's); stream 0 keeps the run's seed, so earlier checkpoints resume as before."""
    config = config_lib.load_config("configs/synth.py")
    own, _ = task_lib.data_configs(config, "train", 4, train=True)
    seeds = {n: task_lib.data_configs(config, "train", 4, train=True, stream=n)[0].seed
             for n in (0, 4, 5, 1000)}
    assert own.seed == seeds[0] == config.seed and len(set(seeds.values())) == 4
    assert seeds == {n: task_lib.data_configs(config, "train", 4, True, stream=n)[0].seed
                     for n in seeds}  # the same for every process and every resume
    assert task_lib.data_configs(config, "train", 4, True, stream=4)[0].source_kwargs == \
        own.source_kwargs


def test_bad_model_setting_names_the_dataclass():
    config = config_lib.load_config("configs/synth.py")
    with config.unlocked():
        config.model.posenet.depth = 3
    with pytest.raises(config_lib.ConfigError, match="PoseNetConfig: unknown setting.*depth"):
        task_lib.model_config(config)


@pytest.mark.xdist_group("spheres_run")  # conftest.spheres_run: trained once, beside tests/test_export.py
def test_both_stages_train_and_validate_on_spheres(spheres_run):
    config, work, result = spheres_run  # conftest: 2 pose steps, 1 shape step, at grid 16 / 8
    assert result["status"] == "done" and result["step"] == 3
    # the object corners are the spheres' axis-aligned boxes'
    for k in ("posenet_j_err_mm", "obj_corner_err_mm", "obj_corner_err_sym_mm", "hand_v_err_mm",
              "obj_v_err_mm", "obj_chamfer_mm"):
        assert result[k] > 0 and result[f"baseline_{k}"] > 0, k
    assert result["obj_corner_err_sym_mm"] <= result["obj_corner_err_mm"] + 1e-3
    assert result["obj_chamfer_mm"] <= result["obj_v_err_mm"] + 1e-3  # order-blind: at most the V err
    assert [(r["stage"], r["step"]) for r in read_metrics(work) if r["split"] == "train"] == [
        ("pose", 1), ("pose", 2), ("shape", 3)]
    assert (work / "val_prediction.png").stat().st_size > 10_000


def test_example_batch_is_read_in_process(monkeypatch):
    """The loop's shape example (one frame) starts no grain worker processes, whatever
    data.workers says (each would import jax and rebuild the source: seconds)."""
    config = config_lib.load_config("configs/synth.py")
    config_lib.apply_overrides(config, ["data.source=spheres", "data.pose_grid=16",
                                        "data.shape_grid=8", "data.num_train=4", "data.workers=2"])
    task = task_lib.build_task(config)
    seen = []
    make = task._pipeline.make_iterator

    def recording(dcfg, tcfg, **kwargs):
        seen.append(dcfg.num_workers)
        return make(dcfg, tcfg, **kwargs)
    monkeypatch.setattr(task._pipeline, "make_iterator", recording)
    batch = task.example_batch(3)
    assert seen == [0] and len(batch["joints"]) == 3
    assert task_lib.data_configs(config, "train", 4, train=True)[0].num_workers == 2


def test_the_object_chamfer_term_is_added_only_when_weighted():
    from types import SimpleNamespace

    import numpy as np

    from sgf_jax.models import losses
    rng = np.random.default_rng(0)
    out = {"voxel_logits": rng.normal(size=(2, 4, 4, 4, 2)), "obj_verts": rng.normal(size=(2, 6, 3)),
           "obj_verts_refined": rng.normal(size=(2, 6, 3))}
    b = {"vox": (rng.random((2, 4, 4, 4, 2)) < 0.2).astype(np.float32),
         "obj_verts": rng.normal(size=(2, 6, 3))}
    w = config_lib.load_config("configs/synth.py").loss
    shape_cfg = SimpleNamespace(hand_only=False)
    assert set(task_lib.stage_losses(out, b, "shape", w, shape_cfg)) == {"voxel", "obj", "obj_refined"}
    with w.unlocked():
        w.obj_chamfer = 0.5
    terms = task_lib.stage_losses(out, b, "shape", w, shape_cfg)
    assert terms["obj_chamfer_refined"][0] == 0.5
    np.testing.assert_allclose(terms["obj_chamfer"][1],
                               losses.vertex_chamfer(out["obj_verts"], b["obj_verts"]), rtol=1e-6)


def test_the_validation_chamfer_equals_evaluates_object_chamfer():
    """The train-time validation's obj_chamfer_mm (on the device, brute force) and evaluate's
    (exact nearest neighbours by k-d tree, on the host) are one metric; the device's keeps no
    (B, N, M) array (at batch 4 and two level-4 icospheres one such array is 105 MB)."""
    import numpy as np

    from sgf_jax.evaluate import runner
    rng = np.random.default_rng(1)
    pred, gt = rng.uniform(-0.5, 0.5, (3, 9, 3)), rng.uniform(-0.5, 0.5, (3, 9, 3))
    acc = runner.Accumulator()
    acc.add({"obj_verts": gt, "center": np.zeros((3, 3)), "cube": np.full(3, 200.0),
             "obj_id": np.zeros(3, int)}, {"obj_verts": pred})
    np.testing.assert_allclose(np.asarray(task_lib._chamfer(pred, gt)).mean() * 100.0 / 10.0,
                               acc.summary()["obj_chamfer_cm"], rtol=1e-5)
    points = jax.ShapeDtypeStruct((4, 2562, 3), jnp.float32)
    compiled = jax.jit(task_lib._chamfer).lower(points, points).compile()
    assert compiled.memory_analysis().temp_size_in_bytes < 4 * 2562 * 2562 * 4 / 10


def test_a_run_trains_and_validates_on_prepared_shards(tmp_path, monkeypatch, caplog):
    """`data.source=shards` with data.root = the folder `prepare --out ROOT/SPLIT` fills: the task
    reads ROOT/train and ROOT/val, builds the network from the hand model arrays the shards carry (the
    synthetic source's, to the bit, with no hand model built again), trains, and validates on one
    pass of the 2 validation frames although 3 batches are asked for. A root that is one split's
    folder, none, or one without a folder for a split is refused in words that say what data.root
    is for shards; so are splits with different meshes, and the evaluation files that need the
    dataset's own frame ids."""
    import numpy as np
    from sgf_jax.data import prepare
    from sgf_jax.data.sources import SynthSource
    from sgf_jax.data.synth import SynthConfig
    from sgf_jax.training import loop

    from tests.conftest import spheres_config

    root = tmp_path / "shards"
    frames = SynthConfig(width=160, height=120, sphere_level=2, sphere_method="project")
    for split, num in (("train", 4), ("val", 2)):  # object spheres projected: no registration
        prepare.prepare(SynthSource(split, frames), root / split, num=num, progress=False,
                        meta={"source": "synth", "split": split})
    want = task_lib.model_assets(SynthSource("train", frames), "procedural")
    config = spheres_config("data.source=shards", f"data.root={root}", "train.stages=pose",
                            "train.pose_steps=1", "eval.num_batches=3")
    with monkeypatch.context() as m:
        import sgf_jax.hands

        def no_hand_model(*args, **kwargs):
            raise AssertionError("the shards' hand model was built again")
        m.setattr(sgf_jax.hands, "get_hand_model", no_hand_model)
        task = task_lib.build_task(config)
    assert sorted(task.model_assets) == sorted(want)  # the joint regressor and tips too
    for k, v in want.items():
        np.testing.assert_array_equal(task.model_assets[k], v, err_msg=k)

    result = loop.train_and_evaluate(config, tmp_path / "run", task=task)
    assert result["status"] == "done" and result["num_examples"] == 2  # not 3 batches of 2
    assert result["posenet_j_err_mm"] > 0

    for bad, error, message in [
            (f"data.root={root / 'train'}", config_lib.ConfigError,
             "holds the shards of one split, not a folder per split"),
            ("data.root=", FileNotFoundError, "shards: no root folder given"),
            (f"data.root={root} data.val_split=valid", FileNotFoundError,
             r"no folder .*valid for split 'valid'; .* holds shards of \['train', 'val'\]")]:
        with pytest.raises(error, match=message):
            task_lib.build_task(spheres_config("data.source=shards", *bad.split()))

    # the official tools' files need the dataset's own frame names / image ids: refused at once
    from sgf_jax.evaluate import runner
    with pytest.raises(ValueError, match=r"--dexycb-results needs the DexYCB source itself .* "
                                         r"\(shards of 'synth'\)"):
        runner.run(config, str(tmp_path / "run"), runner.EvalSettings(
            split="val", dexycb_results=str(tmp_path / "results.txt")))
    assert not (tmp_path / "run" / "eval_val.json").exists()

    # shards carry their meshes: splits of two object sphere levels are refused; one level other
    # than data.sphere_level is said (the network follows the shards)
    other = tmp_path / "other"
    prepare.prepare(SynthSource("val", SynthConfig(width=160, height=120, sphere_level=1,
                                                   sphere_method="project")),
                    other / "val", num=1, progress=False, meta={"source": "synth", "split": "val"})
    (other / "train").symlink_to(root / "train")
    with pytest.raises(config_lib.ConfigError, match="the object meshes of 'train' .* and 'val' .* differ"):
        task_lib.build_task(spheres_config("data.source=shards", f"data.root={other}"))
    with caplog.at_level("WARNING", logger="sgf_jax"):
        task_lib.build_task(spheres_config("data.source=shards", f"data.root={root}",
                                           "data.sphere_level=3"))
    assert "the shards' object spheres are level 2 (162 vertices), data.sphere_level is 3" in caplog.text
