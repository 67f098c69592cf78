"""DexYCB S1 reader on a fixture tree written in the release's formats (sgf_jax.data.dexycb)."""
import os
import shutil

import numpy as np
import pytest

from sgf_jax.data import fixtures as fx
from sgf_jax.data.fixtures import check_on_depth_surface
from sgf_jax.data.dexycb import S1_SUBJECTS, SUBJECTS, DexYcbSource
from sgf_jax.data.sources import make_source
from sgf_jax.io.images import ImageFormatError, write_uint16_depth


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    base = tmp_path_factory.mktemp("dexycb")
    mano = str(base / "mano")
    fx.write_fake_mano(mano)
    root = str(base / "DexYCB")
    truth = fx.write_dexycb_tree(root, mano)  # 10 subjects x 1 sequence x 1 camera x 1-2 frames
    cache = str(base / "cache")
    fx.store_box_approximation(os.path.join(root, "models"), cache)
    return {"base": base, "root": root, "mano": mano, "cache": cache, "truth": truth}


def source(tree, split, root=None, **kw):
    return make_source("dexycb_s1", split, root=root or tree["root"], mano_dir=tree["mano"],
                       cache_dir=tree["cache"], serials=(0,), **kw)


def _key(src, i):
    q, _, f = src.mapping[i]
    return f"{os.path.basename(os.path.dirname(src.sequences[q]['dir']))}/{fx.DEXYCB_SERIALS[0]}/{f}"


def test_s1_split_by_subject(tree):
    for split, n in (("train", 8), ("val", 2), ("test", 2)):  # 2 frames for subjects 0 and 6
        src = source(tree, split)
        assert isinstance(src, DexYcbSource) and len(src) == n
        assert src.hand.side == "right" and src.hand.tip_vertex_ids.shape == (5,)
        subjects = {os.path.basename(os.path.dirname(q["dir"])) for q in src.sequences}
        assert subjects == {SUBJECTS[i] for i in S1_SUBJECTS[split]}


def test_frames_match_ground_truth_and_depth(tree):
    src = source(tree, "train")
    frame = src[0]
    t = tree["truth"][_key(src, 0)]
    np.testing.assert_allclose(frame["joints"], t["joints"], atol=1e-3)
    np.testing.assert_allclose(frame["hand_verts"], t["verts"], atol=0.05)  # pose_m PCA, flat_hand_mean False
    np.testing.assert_allclose(frame["depth"], np.rint(t["depth"]), atol=1e-6)  # uint16 mm
    assert frame["obj_id"] == 2 and frame["obj_verts"].shape == (2562, 3) and not frame["mirrored"]
    np.testing.assert_allclose(frame["obj_verts"].mean(0), t["obj_verts_box"].mean(0), atol=1.0)
    check_on_depth_surface(frame)


def test_invalid_frames_are_skipped_and_counted(tree):
    src = source(tree, "train")
    rec = src[1]  # subject 01, frame 1: joint_3d == -1
    assert rec["_skipped"] == 2 and "invalid_joints" in rec["_reason"]
    assert src.skipped == {"invalid_joints": 1}
    with pytest.raises(ValueError, match="joint_3d is -1"):
        source(tree, "train", on_bad_frame="raise")[1]


def test_left_hands_mirror_keep_skip(tree):
    mirrored = source(tree, "test")  # subject 07 (index 7) is left-handed in the fixture
    i = next(i for i in range(len(mirrored)) if mirrored.sequences[mirrored.mapping[i][0]]["side"] == "left")
    frame, t = mirrored[i], tree["truth"][_key(mirrored, i)]
    assert frame["mirrored"] and t["side"] == "left"
    flip = np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(frame["joints"] * flip, t["joints"], atol=1e-3)
    np.testing.assert_allclose(frame["hand_verts"] * flip, t["verts"], atol=0.05)
    np.testing.assert_allclose(frame["depth"][:, ::-1], np.rint(t["depth"]), atol=1e-6)
    check_on_depth_surface(frame)  # mirrored image, K and points still agree
    kept = source(tree, "test", left_hands="keep")[i]
    assert not kept["mirrored"]
    np.testing.assert_allclose(kept["hand_verts"], t["verts"], atol=0.05)
    check_on_depth_surface(kept)
    skipping = source(tree, "test", left_hands="skip")
    assert len(skipping) == 1 and skipping.excluded == 1


def test_through_the_transform_chain(tree):
    transforms = pytest.importorskip("sgf_jax.data.transforms")
    src = source(tree, "val")
    cfg = transforms.TransformConfig(pose_grid=16, cube_mm=200.0, min_points=16)
    ex = transforms.Transform(cfg, src.hand_faces, src.obj_faces)(src[0], np.random.default_rng(0))
    assert ex["vd_pose"].shape == (16, 16, 2) and ex["joints"].shape == (21, 3)
    assert np.all(np.abs(ex["joints"]) < 1.5)


def test_bad_inputs_name_the_path(tree):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        source(tree, "train", root=str(tree["base"] / "nowhere"))
    root = str(tree["base"] / "broken")
    shutil.copytree(tree["root"], root)
    shutil.rmtree(os.path.join(root, SUBJECTS[8]))
    with pytest.raises(FileNotFoundError, match="20201015-subject-09"):
        source(tree, "test", root=root)
    sdir = os.path.join(root, SUBJECTS[6], "20200709_141754", fx.DEXYCB_SERIALS[0])
    write_uint16_depth(os.path.join(sdir, "aligned_depth_to_color_000000.png"), np.ones((240, 320)))
    with open(os.path.join(sdir, "labels_000001.npz"), "wb") as f:
        f.write(b"PK\x03\x04 truncated")
    src = source(tree, "val", root=root)
    assert src[0]["_skipped"] and src[1]["_skipped"]
    assert src.skipped == {"ImageFormatError": 1, "corrupt_file": 1}
    strict = source(tree, "val", root=root, on_bad_frame="raise")
    with pytest.raises(ImageFormatError, match="aligned_depth_to_color_000000.png.*expected 640x480"):
        strict[0]
    with pytest.raises(ValueError, match="labels_000001.npz: corrupt"):
        strict[1]
    os.remove(os.path.join(root, "calibration", "intrinsics", f"{fx.DEXYCB_SERIALS[0]}_640x480.yml"))
    with pytest.raises(FileNotFoundError, match="_640x480.yml"):
        source(tree, "val", root=root)


def test_fingerprint_names_the_frames_not_their_folder(tree):
    """DexYcbSource.fingerprint (what a saved data position is checked against): the same for a
    copy of the dataset elsewhere, another for other sequences with as many frames."""
    here = source(tree, "train").fingerprint
    copy = str(tree["base"] / "copied" / "DexYCB")
    shutil.copytree(tree["root"], copy)
    assert source(tree, "train", root=copy).fingerprint == here
    subject = os.path.join(copy, SUBJECTS[S1_SUBJECTS["train"][0]])
    [seq] = os.listdir(subject)
    os.rename(os.path.join(subject, seq), os.path.join(subject, seq + "b"))
    renamed = source(tree, "train", root=copy)
    assert len(renamed) == len(source(tree, "train")) and renamed.fingerprint != here
    assert source(tree, "val").fingerprint != source(tree, "test").fingerprint
