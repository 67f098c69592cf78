"""The transform chain: shapes, ground truth vs input voxels, augmentation consistency, bad frames."""
import numpy as np
import pytest

from sgf_jax.data import transforms as T
from sgf_jax.data.sources import SpheresSource
from sgf_jax.geometry import heatmaps, voxels

G = 32


@pytest.fixture(scope="module")
def source():
    return SpheresSource("train", num_frames=8, width=96, height=72)


def _transform(source, **kw):
    cfg = T.TransformConfig(pose_grid=G, **kw)
    return cfg, T.Transform(cfg, source.hand_faces, source.obj_faces)


def test_example_schema(source):
    cfg, tf = _transform(source)
    ex = tf(source[0])
    g = G // 2
    expect = {"vd_pose": ((G, G, G // 8), np.uint8), "vd_shape": ((g, g, 2), np.uint8),
              "hm_hand_factors": ((21, 3, g), np.float32), "hm_obj_factors": ((8, 3, g), np.float32),
              "vox_hand": ((g, g, 2), np.uint8), "vox_obj": ((g, g, 2), np.uint8),
              "hand_verts": ((len(source.hand_unit), 3), np.float32), "obj_verts": ((2562, 3), np.float32),
              "joints": ((21, 3), np.float32), "corners": ((8, 3), np.float32),
              "center": ((3,), np.float32), "cube": ((), np.float32), "obj_id": ((), np.int32),
              "frame_id": ((), np.int64), "has_hand": ((), np.bool_), "_nan_pixels": ((), np.int32),
              "_few_points": ((), np.int32)}
    assert set(ex) == set(expect)
    for k, (shape, dtype) in expect.items():
        assert np.shape(ex[k]) == shape and np.asarray(ex[k]).dtype == dtype, k


def test_unaugmented_example_matches_geometry_reference(source):
    """No augmentation: V_D equals geometry.voxelize of the cropped points; targets = normalize."""
    cfg, tf = _transform(source)
    frame = source[1]
    ex = tf(frame)
    center = T.reference_point(frame)
    np.testing.assert_allclose(center, (frame["joints"][0] + frame["obj_corners"].mean(0)) / 2, atol=1e-4)
    from sgf_jax.geometry import camera
    p = voxels.crop(camera.depth_to_points(frame["depth"], frame["K"]), center, 200.0)
    p = np.round(p * T.QUANT).astype(np.int16).astype(np.float32) / T.QUANT  # the int16 transport
    np.testing.assert_array_equal(voxels.unpack_bits(ex["vd_pose"], G), voxels.voxelize(p, G))
    np.testing.assert_array_equal(voxels.unpack_bits(ex["vd_shape"], G // 2), voxels.voxelize(p, G // 2))
    np.testing.assert_allclose(ex["joints"], voxels.normalize(frame["joints"], center, 200.0), atol=1e-6)
    np.testing.assert_allclose(ex["hm_hand_factors"], heatmaps.gaussian_factors(ex["joints"], G // 2), atol=1e-6)


@pytest.mark.parametrize("augment", [False, True])
def test_shape_targets_cover_occupied_input_voxels(source, augment):
    """Every occupied V_D voxel (at g) of the scene is on the hand or object surface target.

    Depth points lie exactly on the sphere meshes' smooth surfaces, the targets are sampled from the
    faceted meshes (chord error < 0.2 voxel), so the covered fraction must be near 1 (measured
    0.98 / 0.99 without / with augmentation at 32/16; with a one-voxel tolerance > 0.999).
    """
    cfg, tf = _transform(source, augment=augment)
    rng = np.random.default_rng(0)
    covered = []
    for i in range(4):
        ex = tf(source[i], rng)
        g = cfg.g
        vd = voxels.unpack_bits(ex["vd_shape"], g).astype(bool)
        # dilate the targets by one voxel: a depth point and its sample may straddle a voxel face
        tgt = voxels.unpack_bits(ex["vox_hand"], g) | voxels.unpack_bits(ex["vox_obj"], g)
        pad = np.pad(tgt, 1)
        dil = np.zeros_like(tgt)
        for dx in range(3):
            for dy in range(3):
                for dz in range(3):
                    dil |= pad[dx:dx + g, dy:dy + g, dz:dz + g]
        covered.append((vd & (tgt > 0)).sum() / vd.sum())
        assert (vd & (dil > 0)).sum() / vd.sum() > 0.999
    print(f"augment={augment}: covered fraction {np.mean(covered):.4f}")
    assert np.mean(covered) > 0.9, covered


def test_augmentation_moves_points_and_targets_together(source):
    """A joint on the depth surface stays on the surface: its augmented voxel is occupied in V_D."""
    frame = dict(source[2])
    K, depth = frame["K"], frame["depth"]
    v, u = np.argwhere(depth > 0)[len(np.argwhere(depth > 0)) // 2]
    z = depth[v, u]
    on_surface = np.array([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], np.float32)
    frame["joints"] = np.repeat(on_surface[None], 21, axis=0)
    frame["center"] = on_surface + np.float32(7.0)  # off the voxel grid's lattice
    cfg, tf = _transform(source, augment=True)
    for seed in range(5):
        rng = np.random.default_rng(seed)
        ex = tf(frame, rng)
        A, t = T.sample_augmentation(cfg, np.random.default_rng(seed))
        assert not np.allclose(A, np.eye(3))
        expect = voxels.normalize(on_surface, frame["center"], 200.0) @ A.T + t
        np.testing.assert_allclose(ex["joints"][0], expect, atol=1e-5)
        q = voxels.to_grid(ex["joints"][0], G)
        cell = np.floor(q).astype(int)
        if np.abs(q - np.round(q)).min() < 1e-3:  # on a voxel face: float32 rounding may go either way
            continue
        assert voxels.unpack_bits(ex["vd_pose"], G)[tuple(cell)] == 1


def test_augmentation_deterministic_and_off_at_eval(source):
    cfg, tf = _transform(source, augment=True)
    a = tf(source[3], np.random.default_rng(7))
    b = tf(source[3], np.random.default_rng(7))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    _, tf_eval = _transform(source, augment=False)
    c = tf_eval(source[3], np.random.default_rng(7))
    d = tf_eval(source[3], np.random.default_rng(8))
    np.testing.assert_array_equal(c["vd_pose"], d["vd_pose"])
    assert not np.array_equal(a["joints"], c["joints"])


def test_empty_crop_raises_or_is_skipped(source):
    frame = dict(source[0])
    frame["center"] = np.array([5000.0, 0.0, 500.0], np.float32)  # nothing there
    _, tf = _transform(source)
    with pytest.raises(T.EmptyCropError, match="min_points"):
        tf(frame)
    _, tf_skip = _transform(source, on_empty="skip")
    marker = tf_skip(frame)
    assert marker["_skipped"] == 1 and "points in the" in marker["_reason"]
    assert tf_skip(marker) is marker  # a source's own skip marker passes through


def test_nan_depth_missing_or_raise(source):
    frame = dict(source[0])
    depth = frame["depth"].copy()
    ys, xs = np.nonzero(depth > 0)
    depth[ys[:10], xs[:10]] = np.nan
    frame["depth"] = depth
    _, tf = _transform(source)
    ex = tf(frame)
    assert ex["_nan_pixels"] == 10
    ref = tf(source[0])
    assert voxels.unpack_bits(ex["vd_pose"], G).sum() <= voxels.unpack_bits(ref["vd_pose"], G).sum()
    _, tf_raise = _transform(source, on_nan="raise")
    with pytest.raises(T.FrameError, match="NaN"):
        tf_raise(frame)


def test_config_errors():
    with pytest.raises(ValueError, match="pose_grid"):
        T.TransformConfig(pose_grid=33)
    with pytest.raises(ValueError, match="on_empty"):
        T.TransformConfig(on_empty="ignore")


def test_mesh_sampler_spacing():
    from sgf_jax.geometry import icosphere
    verts, faces = icosphere(1)
    s = T.MeshSampler(faces)
    pts = s(verts, spacing=0.1)
    assert len(np.unique(np.round(pts, 5), axis=0)) == len(pts)  # no repeated samples
    # every point of the faceted surface is within one spacing of a sample
    rng = np.random.default_rng(0)
    w = rng.dirichlet([1, 1, 1], size=500).astype(np.float32)
    tri = verts[faces[rng.integers(0, len(faces), 500)]]
    q = np.einsum("nk,nkc->nc", w, tri)
    d = np.sqrt(((q[:, None] - pts[None]) ** 2).sum(-1)).min(1)
    assert d.max() < 0.1


def test_synth_frames_targets_cover_input_voxels():
    """On the synthetic source (clean depth, no table) the hand + object surface targets hold the
    occupied input voxels at g (measured 0.97 exact, 1.00 within one voxel at 32/16)."""
    synth = pytest.importorskip("sgf_jax.data.synth")
    from sgf_jax.data.sources import SynthSource
    src = SynthSource("train", width=160, height=120, noise=False, table_prob=0.0,
                      sphere_method="project", sphere_level=3)
    del synth
    cfg = T.TransformConfig(pose_grid=32, augment=True, min_points=16)
    tf = T.Transform(cfg, src.hand_faces, src.obj_faces)
    exact, near = [], []
    for i in range(3):
        ex = tf(src[i], np.random.default_rng(i))
        g = cfg.g
        vd = voxels.unpack_bits(ex["vd_shape"], g).astype(bool)
        tgt = (voxels.unpack_bits(ex["vox_hand"], g) | voxels.unpack_bits(ex["vox_obj"], g)).astype(bool)
        pad = np.pad(tgt, 1)
        dil = np.zeros_like(tgt)
        for d in np.ndindex(3, 3, 3):
            dil |= pad[d[0]:d[0] + g, d[1]:d[1] + g, d[2]:d[2] + g]
        exact.append((vd & tgt).sum() / vd.sum())
        near.append((vd & dil).sum() / vd.sum())
    print(f"synth: covered exact {np.mean(exact):.3f}, within one voxel {np.mean(near):.3f}")
    assert np.mean(exact) > 0.9 and np.mean(near) > 0.98


def test_empty_crop_kept_for_a_prediction(source):
    """on_empty='keep' (what a benchmark submission needs): the frame becomes an example from the
    points there are (none here), flagged; the pipeline counts it."""
    frame = dict(source[0])
    frame["center"] = np.array([5000.0, 0.0, 500.0], np.float32)  # nothing there
    _, tf_keep = _transform(source, on_empty="keep")
    ex = tf_keep(frame)
    assert ex["_few_points"] == 1 and not np.any(ex["vd_pose"]) and not np.any(ex["vd_shape"])
    assert ex["frame_id"] == frame["frame_id"] and ex["hand_verts"].shape == (len(frame["hand_verts"]), 3)
    assert tf_keep(dict(source[0]))["_few_points"] == 0
