"""HO-3D reader on a fixture tree written in the release's formats (sgf_jax.data.ho3d)."""
import os
import pickle
import shutil

import numpy as np
import pytest

from sgf_jax.data import fixtures as fx
from sgf_jax.data.fixtures import check_on_depth_surface, depth_at
from sgf_jax.data.ho3d import Ho3dSource
from sgf_jax.io.images import ImageFormatError, write_ho3d_depth


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    base = tmp_path_factory.mktemp("ho3d")
    mano = str(base / "mano")
    fx.write_fake_mano(mano)
    root = str(base / "HO3D_v3")
    truth = fx.write_ho3d_tree(root, mano, version=3)
    cache = str(base / "cache")
    fx.store_box_approximation(str(base / "YCB_Video_Models" / "models"), cache)
    return {"base": base, "root": root, "mano": mano, "cache": cache, "truth": truth}


def source(tree, split, root=None, **kw):
    kw.setdefault("valid_every", 2)
    return Ho3dSource(split, root=root or tree["root"], mano_dir=tree["mano"], cache_dir=tree["cache"], **kw)


def test_splits_by_sequence(tree):
    from sgf_jax.data.sources import make_source
    train = source(tree, "train")
    val = make_source("ho3d_v3", "valid", root=tree["root"], mano_path=tree["mano"] + "/MANO_RIGHT.pkl",
                      cache_dir=tree["cache"], valid_every=2)  # as configs pass it
    assert isinstance(val, Ho3dSource) and val.settings.version == 3
    assert [q for q, _ in train.items] == ["ABF10", "ABF10"] and [q for q, _ in val.items] == ["MC1", "MC1"]
    named = source(tree, "valid", valid_sequences=("ABF10",))
    assert {q for q, _ in named.items} == {"ABF10"}
    assert len(source(tree, "train_all")) == 4
    with pytest.raises(ValueError, match="not in train.txt"):
        source(tree, "val", valid_sequences=("XYZ1",))


def test_train_frames_match_ground_truth_and_depth(tree):
    src = source(tree, "train_all")
    frame = src[0]
    t = tree["truth"]["train/ABF10/0000"]
    assert frame["depth"].shape == (480, 640) and frame["K"].shape == (3, 3)
    np.testing.assert_allclose(frame["joints"], t["joints"], atol=1e-3)
    np.testing.assert_allclose(frame["hand_verts"], t["verts"], atol=0.05)  # MANO from handPose, OpenGL
    np.testing.assert_allclose(frame["obj_corners"], t["corners"], atol=1e-3)
    np.testing.assert_allclose(frame["depth"], t["depth"], atol=0.07)  # HO-3D quantisation: 0.125 mm steps
    assert frame["obj_verts"].shape == (2562, 3) and frame["obj_id"] == 2 and frame["has_hand"]
    # the object's sphere vertices lie on the box: back in the box frame, the largest |coord|/half = 1
    c = t["corners"]
    center = c.mean(0)
    R = np.stack([(c[4] - c[0]), (c[2] - c[0]), (c[1] - c[0])], 1)
    R /= np.linalg.norm(R, axis=0)
    local = (frame["obj_verts"] - center) @ R
    np.testing.assert_allclose(np.max(np.abs(local) / (np.array(fx.BOX_SIZE_M) * 500), axis=1), 1, atol=1e-3)
    check_on_depth_surface(frame)


def test_none_fields_are_skipped_and_counted(tree, caplog):
    src = source(tree, "train_all")
    rec = src[1]  # ABF10/0001 has None fields
    assert rec["_skipped"] == 2 and "none_fields" in rec["_reason"] and rec["frame_id"] == 1
    assert src.skipped["none_fields"] == 1 and "ABF10/meta/0001.pkl" in caplog.text
    assert src.scan() == {"frames": 4, "ok": 3, "skipped": {"none_fields": 2}}
    with pytest.raises(ValueError, match="'handPose' is None"):
        source(tree, "train_all", on_bad_frame="raise")[1]


def test_evaluation_split_has_root_and_object_only(tree):
    src = source(tree, "evaluation")
    assert len(src) == 2
    for i, key in enumerate(["evaluation/SM1/0000", "evaluation/SM1/0001"]):
        frame, t = src[i], tree["truth"][key]
        assert not frame["has_hand"]
        np.testing.assert_allclose(frame["joints"], np.tile(t["wrist"], (21, 1)), atol=1e-3)
        np.testing.assert_allclose(frame["center"], (t["wrist"] + t["corners"].mean(0)) / 2, atol=1e-3)
        d = depth_at(frame, frame["joints"][:1])[0]
        assert d - 0.5 <= frame["joints"][0, 2] <= d + 35.0


def test_through_the_transform_chain(tree):
    transforms = pytest.importorskip("sgf_jax.data.transforms")
    from sgf_jax.geometry import voxels
    src = source(tree, "train_all")
    frame = src[0]
    cfg = transforms.TransformConfig(pose_grid=16, cube_mm=200.0, min_points=16)
    ex = transforms.Transform(cfg, src.hand_faces, src.obj_faces)(frame, np.random.default_rng(0))
    assert ex["vd_pose"].shape == (16, 16, 2) and ex["hand_verts"].shape == (778, 3)
    assert ex["obj_verts"].shape == (2562, 3) and bool(ex["has_hand"])
    occ = voxels.unpack_bits(ex["vd_pose"], 16)
    centres = (np.argwhere(occ) + 0.5) / 16 * 2 - 1  # cube frame
    inside = np.all(np.abs(ex["joints"]) < 1, axis=1)
    dist = np.min(np.linalg.norm(ex["joints"][inside, None] - centres[None], axis=-1), axis=1) * 100.0  # mm
    assert inside.sum() >= 10 and np.median(dist) < 20.0 and dist.max() < 40.0


def _copy(tree, name):
    dst = tree["base"] / name
    if not dst.exists():
        shutil.copytree(tree["root"], dst)
    return str(dst)


def test_missing_root_and_split_file(tree):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        source(tree, "train", root=str(tree["base"] / "nowhere"))
    root = _copy(tree, "no_list")
    os.remove(os.path.join(root, "evaluation.txt"))
    with pytest.raises(FileNotFoundError, match="evaluation.txt"):
        source(tree, "evaluation", root=root, models_dir=str(tree["base"] / "YCB_Video_Models" / "models"))


def test_corrupt_and_wrong_size_depth(tree):
    root = _copy(tree, "bad_depth")
    models = str(tree["base"] / "YCB_Video_Models" / "models")
    png = os.path.join(root, "train", "MC1", "depth", "0000.png")
    with open(png, "r+b") as f:
        f.truncate(os.path.getsize(png) // 3)
    write_ho3d_depth(os.path.join(root, "train", "MC1", "depth", "0001.png"), np.ones((240, 320)))
    src = source(tree, "train_all", root=root, models_dir=models)
    assert src[2]["_skipped"] and src[3]["_skipped"]
    assert src.skipped["ImageFormatError"] == 2
    strict = source(tree, "train_all", root=root, models_dir=models, on_bad_frame="raise")
    with pytest.raises(ImageFormatError, match="MC1/depth/0000.png"):
        strict[2]
    with pytest.raises(ImageFormatError, match="320x240.*expected 640x480"):
        strict[3]


def test_unknown_object_name(tree):
    root = _copy(tree, "bad_object")
    path = os.path.join(root, "train", "ABF10", "meta", "0000.pkl")
    with open(path, "rb") as f:
        meta = pickle.load(f)
    meta["objName"] = "999_unicorn"
    with open(path, "wb") as f:
        pickle.dump(meta, f, protocol=2)
    with pytest.raises(ValueError, match="unknown YCB object name '999_unicorn'"):
        source(tree, "train_all", root=root, models_dir=str(tree["base"] / "YCB_Video_Models" / "models"))


def _reordered(tree):
    """A copy of the tree whose train.txt lists its frames in the reverse order."""
    exists = (tree["base"] / "reordered").exists()
    root = _copy(tree, "reordered")
    if not exists:
        listing = os.path.join(root, "train.txt")
        with open(listing) as f:
            lines = f.read().split()
        with open(listing, "w") as f:
            f.write("\n".join(lines[::-1]) + "\n")
    return root


def test_a_saved_position_is_taken_up_on_a_moved_copy_but_not_on_other_frames(tree):
    """The data position of a run on HO-3D is taken up on a copy of the dataset in another folder
    (a node's scratch) and refused where train.txt lists the same number of frames in another
    order (Ho3dSource.fingerprint: the frame list, not its folder)."""
    import json

    from sgf_jax.data import pipeline
    from sgf_jax.data.transforms import TransformConfig
    moved, reordered = _copy(tree, "moved"), _reordered(tree)

    def make(root):
        return pipeline.make_iterator(pipeline.DataConfig(
            source="ho3d_v3", split="train_all", batch_size=1, seed=3, shard_by_process=False,
            source_kwargs={"root": root, "mano_dir": tree["mano"], "cache_dir": tree["cache"]}),
            TransformConfig(pose_grid=16, cube_mm=200.0, min_points=16))

    with make(tree["root"]) as it:
        next(it)
        state = it.get_state()
        want = next(it)
    assert json.loads(state)["source_fingerprint"] == source(tree, "train_all").fingerprint
    assert source(tree, "train_all", root=moved).fingerprint == source(tree, "train_all").fingerprint
    with make(moved) as it:
        assert it.state_mismatch(state) == []
        it.set_state(state)
        got = next(it)
    for k in want:
        np.testing.assert_array_equal(want[k], got[k], err_msg=k)
    with make(reordered) as it:
        [problem] = it.state_mismatch(state)
        assert "holds other records than the saved" in problem and "fingerprint" in problem
        with pytest.raises(ValueError, match="cannot be taken up here: source"):
            it.set_state(state)


def _stopping_crop(crop, n):
    """``crop`` (prepare's crop_frame) raising at its n-th call, as a kill of prepare there."""
    calls = []

    def stopping(frame, cfg):
        calls.append(frame["frame_id"])
        if len(calls) == n:
            raise RuntimeError(f"stopped at crop {n}")
        return crop(frame, cfg)
    return stopping


def test_a_stopped_prepare_resumes_on_the_dataset_moved_but_not_on_other_frames(tree, tmp_path,
                                                                                 monkeypatch, capsys):
    """`python -m sgf_jax.data.prepare --source ho3d_v3` stopped after its first shard goes on
    when run again with the dataset at another root (spelled with a trailing slash) and ends with
    a straight run's records; the same command on a train.txt listing the frames in another order
    is refused (its fingerprint), naming it. (Before, a dataset source's repr held its memory
    address, so such a prepare never resumed.)"""
    import json

    from sgf_jax.data import prepare, shards
    from sgf_jax.data.sources import ShardSource

    def run(root, out):
        return prepare.main(["--source", "ho3d_v3", "--arg", f"root={root}", "--arg", f"mano_dir={tree['mano']}",
                             "--arg", f"cache_dir={tree['cache']}", "--split", "train_all",
                             "--out", str(out), "--records-per-shard", "1"])

    def records(folder):
        src = ShardSource(path=str(folder))
        return [shards.serialize(src[i]) for i in range(len(src))]

    assert run(tree["root"], tmp_path / "straight") == 0
    assert "1 frames skipped: 1 unreadable or incomplete" in capsys.readouterr().out  # frame 1: None fields
    out = tmp_path / "stopped"
    monkeypatch.setattr(prepare, "crop_frame", _stopping_crop(prepare.crop_frame, 3))
    with pytest.raises(Exception, match="stopped at crop 3"):
        run(tree["root"], out)
    monkeypatch.undo()
    assert json.loads((out / shards.PROGRESS).read_text())["shards_done"] >= 1
    capsys.readouterr()
    assert run(_reordered(tree), out) == 2
    err = capsys.readouterr().err
    assert "other settings (meta.source_fingerprint differ)" in err, err
    assert run(_copy(tree, "moved") + "/", out) == 0
    assert "resuming after shard" in capsys.readouterr().err
    assert records(out) == records(tmp_path / "straight")
    assert json.loads((out / "meta.json").read_text())["source_repr"].startswith(
        "Ho3dSource(split='train_all', len=4, cache_dir=")  # the same in every run (no address)


def test_a_stopped_prepare_from_a_config_resumes_however_the_config_is_named(tree, tmp_path,
                                                                             monkeypatch, capsys):
    """The resume key is the source's settings (`task.source_kwargs` of the config), not the
    command's words: the same config named by another path, with an override that does not touch
    the data, goes on; one that changes a setting of the source (data.valid_every) does not."""
    from sgf_jax.data import prepare
    from sgf_jax.data.ycb import default_cache_dir

    monkeypatch.setenv("SGF_JAX_CACHE", tree["cache"])
    # the config's sources read the object approximations from $SGF_JAX_CACHE/ycb: the fixture's
    # box stored there too (else the first run registers it, ~35 s, which this test is not about)
    fx.store_box_approximation(str(tree["base"] / "YCB_Video_Models" / "models"), default_cache_dir())
    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = tmp_path / "stopped"

    def run(config, *overrides):
        return prepare.main(["--config", config, f"--config.data.root={tree['root']}",
                             f"--config.data.mano_path={tree['mano']}", "--split", "train_all",
                             "--out", str(out), "--records-per-shard", "1", *overrides])

    with monkeypatch.context() as m:
        m.setattr(prepare, "crop_frame", _stopping_crop(prepare.crop_frame, 2))
        with pytest.raises(Exception, match="stopped at crop 2"):
            run(os.path.join(repo, "configs", "ho3d_v3.py"))
    capsys.readouterr()
    assert run(os.path.join(repo, "configs", "ho3d_v3.py"), "--config.data.valid_every=3") == 2
    assert "meta.source_kwargs differ" in capsys.readouterr().err
    monkeypatch.chdir(repo)
    assert run("./configs/ho3d_v3.py", "--config.train.pose_steps=7") == 0
    assert "resuming after shard" in capsys.readouterr().err
