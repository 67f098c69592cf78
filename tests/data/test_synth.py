"""Synthetic frames: contract, determinism, depth vs ground truth, penetration."""
import dataclasses

import numpy as np
import pytest
from scipy.ndimage import minimum_filter

from sgf_jax.data.synth import SynthConfig, SynthFrames, penetration_stats
from sgf_jax.geometry.camera import depth_to_points, project
from sgf_jax.hands import get_hand_model
from sgf_jax.objects.library import SEEN_OBJECTS, UNSEEN_OBJECTS, object_id

CFG = SynthConfig(width=160, height=120, sphere_level=2, sphere_method="project",
                  num_train=50, num_val=10, num_test=10)
FIELDS = {"depth": ((120, 160), np.float32), "K": ((3, 3), np.float32),
          "joints": ((21, 3), np.float32), "hand_verts": ((780, 3), np.float32),
          "obj_verts": ((162, 3), np.float32), "obj_corners": ((8, 3), np.float32),
          "obj_id": ((), np.int32), "frame_id": ((), np.int64), "hand_pose": ((48,), np.float32),
          "hand_shape": ((3,), np.float32), "hand_trans": ((3,), np.float32),
          "center": ((3,), np.float32), "has_hand": ((), np.bool_)}


@pytest.fixture(scope="module")
def train():
    return SynthFrames(CFG, "train")


def test_frame_contract(train):
    frame = train[0]
    assert set(frame) == set(FIELDS)
    for key, (shape, dtype) in FIELDS.items():
        assert np.shape(frame[key]) == shape and np.asarray(frame[key]).dtype == dtype, key
    assert len(train) == 50 and train.hand_faces.shape == (1536, 3)
    assert train.obj_faces.shape == (320, 3) and train.hand_model_name == "procedural"
    np.testing.assert_allclose(frame["K"], [[153.5, 0, 80], [0, 153.5, 60], [0, 0, 1]])
    assert 300.0 <= np.linalg.norm(frame["obj_corners"].mean(0)[2]) <= 800.0
    with pytest.raises(IndexError):
        train[50]


def test_same_seed_and_index_is_bitwise_identical(train):
    a, b = train[7], SynthFrames(CFG, "train")[7]
    c = train[7]
    for key in a:
        assert np.asarray(a[key]).tobytes() == np.asarray(b[key]).tobytes(), key
        assert np.asarray(a[key]).tobytes() == np.asarray(c[key]).tobytes(), key
    other = SynthFrames(dataclasses.replace(CFG, seed=1), "train")[7]
    assert not np.array_equal(other["joints"], a["joints"])


def test_splits_use_their_objects_and_distinct_ids(train):
    test = SynthFrames(CFG, "test")
    seen = {object_id(n) for n in SEEN_OBJECTS}
    unseen = {object_id(n) for n in UNSEEN_OBJECTS}
    assert {int(train[i]["obj_id"]) for i in range(6)} <= seen
    assert {int(test[i]["obj_id"]) for i in range(4)} <= unseen
    assert int(train[0]["frame_id"]) != int(test[0]["frame_id"])


def test_hand_pose_reproduces_the_mesh(train):
    frame = train[3]
    hand = get_hand_model(train.hand_model_name)
    verts, joints = hand(frame["hand_pose"].astype(np.float64),
                         frame["hand_shape"].astype(np.float64),
                         frame["hand_trans"].astype(np.float64))
    np.testing.assert_allclose(verts, frame["hand_verts"], atol=0.05)
    np.testing.assert_allclose(joints, frame["joints"], atol=0.05)


@pytest.mark.parametrize("noise", [False, True])
def test_ground_truth_lies_on_the_depth_surface(noise):
    cfg = dataclasses.replace(CFG, noise=noise, table_prob=0.0)
    src = SynthFrames(cfg, "train")
    tol = 3.0 if not noise else 8.0  # mm; noise: 1.5 mm Gaussian and missing pixels
    seen = {"hand_verts": [], "obj_verts": []}
    for i in range(6):
        f = src[i]
        K = f["K"].astype(np.float64)
        depth = f["depth"]
        blocked = np.where(depth > 0, depth, np.inf)
        nearest = minimum_filter(blocked, size=3)  # the nearest surface around each pixel
        full = minimum_filter((depth > 0).astype(np.uint8), size=3) == 1  # no pixel missing there
        for key in ("hand_verts", "obj_verts"):
            v = f[key].astype(np.float64)
            uv = np.round(project(v, K)).astype(int)
            assert ((uv >= 0) & (uv < [160, 120])).all(), key
            d = depth[uv[:, 1], uv[:, 0]]
            # no vertex in front of every rendered surface around it (the render missed nothing)
            in_front = v[:, 2] < nearest[uv[:, 1], uv[:, 0]] - tol
            if noise:  # a dropped pixel can hide a thin finger: judge only where none is missing
                in_front &= full[uv[:, 1], uv[:, 0]]
            assert in_front.mean() <= (0.0 if not noise else 0.01), (i, key, in_front.mean())
            seen[key].append((d > 0) & (np.abs(d - v[:, 2]) < tol))  # seen by the camera
        pts = depth_to_points(depth, K)  # the depth map back-projects near the scene
        centre = f["center"]
        assert np.median(np.linalg.norm(pts - centre, axis=1)) < 150.0
    for key, flags in seen.items():  # a frame may hide one part behind the other, not all frames
        assert np.concatenate(flags).mean() > 0.1, key


def test_joints_project_inside_the_image(train):
    for i in range(8):
        f = train[i]
        uv = project(f["joints"].astype(np.float64), f["K"].astype(np.float64))
        assert ((uv >= 0) & (uv <= [159, 119])).all(), i


def test_noise_and_table():
    clean = SynthFrames(dataclasses.replace(CFG, noise=False, table_prob=1.0), "train")[2]
    noisy = SynthFrames(dataclasses.replace(CFG, table_prob=1.0), "train")[2]
    both = (clean["depth"] > 0) & (noisy["depth"] > 0)
    diff = noisy["depth"][both] - clean["depth"][both]
    assert 0.8 < diff.std() < 2.5  # about 1.5 mm Gaussian
    assert (noisy["depth"] == 0).sum() > (clean["depth"] == 0).sum()  # missing pixels added
    assert (clean["depth"] > 0).mean() > 0.3  # the table fills the lower image


def test_mean_penetration_is_small(train):
    stats = penetration_stats(train, range(12))
    assert stats["mean_max_mm"] < 1.5, stats  # measured ~0.14 mm over 100 frames
    assert stats["frac_contact_2mm"] > 0.6, stats


def test_render_is_exact_on_a_known_plane():
    from sgf_jax.data.synth.render import LABEL_OBJECT, render_depth
    K = CFG.intrinsics().astype(np.float64)
    quad = np.array([[-80.0, -60.0, 500.0], [80.0, -60.0, 500.0], [80.0, 60.0, 560.0],
                     [-80.0, 60.0, 560.0]])  # a plane tilted about x
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    out = render_depth([(quad, faces, LABEL_OBJECT)], K, 120, 160)
    hit = out.depth > 0
    assert hit.sum() > 1000 and (out.label[hit] == LABEL_OBJECT).all()
    pts = depth_to_points(out.depth, K).astype(np.float64)
    normal = np.cross(quad[1] - quad[0], quad[2] - quad[0])
    normal /= np.linalg.norm(normal)
    np.testing.assert_allclose((pts - quad[0]) @ normal, 0.0, atol=1e-3)  # on the plane, mm
    table = render_depth([(quad, faces, LABEL_OBJECT)], K, 120, 160,
                         table=(np.array([0.0, -1.0, 0.0]), -100.0))  # the plane y = 100
    below = table.depth[-1] > 0
    assert below.all() and (table.label[-1] == 3).all()
    last_row = np.zeros_like(table.depth)
    last_row[-1] = table.depth[-1]
    np.testing.assert_allclose(depth_to_points(last_row, K)[:, 1], 100.0, atol=1e-2)


def test_fixed_object_rotation_keeps_the_model_frame(train):
    """object_rotation='fixed': every object in its model frame's orientation (the rest of the
    scene drawn as with 'uniform'); an unknown value is an error naming the field; the training
    config's data.object_rotation reaches the source (and older saved configs without it read as
    'uniform', through config.from_saved as evaluate / export read them)."""
    from sgf_jax import config as config_lib
    from sgf_jax.training import task

    fixed = SynthFrames(dataclasses.replace(CFG, object_rotation="fixed"), "train")
    for i in range(3):
        scene = fixed.scene(i)
        np.testing.assert_array_equal(scene["rot_o"], np.eye(3))
        np.testing.assert_allclose(scene["obj_mesh_verts"], scene["obj"].mesh.vertices + scene["t_o"])
        np.testing.assert_allclose(fixed[i]["obj_corners"], scene["obj"].corners + scene["t_o"], atol=1e-3)
    assert not np.allclose(train.scene(0)["rot_o"], np.eye(3))
    with pytest.raises(ValueError, match="object_rotation"):
        SynthFrames(dataclasses.replace(CFG, object_rotation="upright"), "train")

    config = config_lib.apply_overrides(config_lib.load_config("configs/synth.py"),
                                        ["data.object_rotation=fixed"])
    assert task.source_kwargs(config, "train")["synth_config"].object_rotation == "fixed"
    old = config.to_dict()  # a run saved before the option existed, read back as evaluate does
    del old["data"]["object_rotation"]
    old = config_lib.from_saved(old)
    assert task.source_kwargs(old, "train")["synth_config"].object_rotation == "uniform"
