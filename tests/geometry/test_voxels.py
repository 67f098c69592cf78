import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.geometry import heatmaps, voxels


def test_normalize_roundtrip_and_crop():
    rng = np.random.default_rng(0)
    c = np.array([10.0, -20.0, 500.0], np.float32)
    p = c + rng.uniform(-150, 150, (1000, 3)).astype(np.float32)
    n = voxels.normalize(p, c, 200.0)
    np.testing.assert_allclose(voxels.denormalize(n, c, 200.0), p, atol=1e-3)
    inside = voxels.crop(p, c, 200.0)
    expected = n[np.all((n >= -1) & (n < 1), axis=1)]
    np.testing.assert_allclose(inside, expected, atol=1e-6)
    assert inside.min() >= -1 and inside.max() < 1


@pytest.mark.parametrize("grid", [8, 16, 44])
def test_voxelize_decode_within_half_voxel(grid):
    rng = np.random.default_rng(grid)
    pts = rng.uniform(-1, 1, (20, 3)).astype(np.float32)
    for p in pts:
        vox = voxels.voxelize(p[None], grid)
        assert vox.sum() == 1 and vox.dtype == np.uint8
        cell = np.argwhere(vox)[0]
        centre = voxels.from_grid(cell + 0.5, grid)
        assert np.all(np.abs(centre - p) <= 1.0 / grid + 1e-6)  # half a voxel = 1/grid in cube frame
    # decoding a heatmap placed at the voxel centre gives back the point within half a voxel
    vox_kp = voxels.from_grid(np.floor(voxels.to_grid(pts, grid)) + 0.5, grid)
    dec = np.asarray(heatmaps.decode(jnp.asarray(heatmaps.dense_heatmaps(vox_kp, grid))))
    assert np.all(np.abs(dec - pts) <= 1.0 / grid + 1e-5)


def test_voxelize_jnp_matches_numpy_and_mask():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1.2, 1.2, (500, 3)).astype(np.float32)
    ref = voxels.voxelize(pts, 16)
    out = jax.jit(voxels.voxelize_jnp, static_argnums=1)(jnp.asarray(pts), 16)
    np.testing.assert_array_equal(np.asarray(out), ref)
    mask = np.arange(500) < 200
    out = jax.jit(voxels.voxelize_jnp, static_argnums=1)(jnp.asarray(pts), 16, jnp.asarray(mask))
    np.testing.assert_array_equal(np.asarray(out), voxels.voxelize(pts[:200], 16))
    batched = jax.vmap(lambda p: voxels.voxelize_jnp(p, 16))(jnp.stack([pts, pts[::-1]]))
    assert batched.shape == (2, 16, 16, 16)


@pytest.mark.parametrize("grid", [8, 16, 44])
def test_pack_unpack_roundtrip(grid):
    rng = np.random.default_rng(2)
    vox = (rng.uniform(size=(2, grid, grid, grid)) < 0.3).astype(np.uint8)
    packed = voxels.pack_bits(vox)
    assert packed.shape == (2, grid, grid, voxels.packed_size(grid)) and packed.dtype == np.uint8
    np.testing.assert_array_equal(voxels.unpack_bits(packed, grid), vox)
    pj = jax.jit(voxels.pack_bits)(jnp.asarray(vox))
    np.testing.assert_array_equal(np.asarray(pj), packed)
    uj = jax.jit(voxels.unpack_bits, static_argnums=1)(pj, grid)
    np.testing.assert_array_equal(np.asarray(uj), vox)
    with pytest.raises(ValueError, match="packed"):
        voxels.unpack_bits(packed[..., :1], grid + 16)
