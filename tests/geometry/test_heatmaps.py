import jax
import jax.numpy as jnp
import numpy as np

from sgf_jax.geometry import heatmaps, voxels


def _dense_reference(kp_norm, grid, sigma=1.7):
    q = voxels.to_grid(kp_norm.astype(np.float64), grid)  # (K, 3)
    c = np.stack(np.meshgrid(*[np.arange(grid) + 0.5] * 3, indexing="ij"), -1)  # (g, g, g, 3)
    d2 = ((c[..., None, :] - q) ** 2).sum(-1)  # (g, g, g, K)
    return np.exp(-d2 / (2 * sigma ** 2))


def test_separable_equals_dense_numpy_and_jnp():
    rng = np.random.default_rng(0)
    kp = rng.uniform(-0.9, 0.9, (5, 3)).astype(np.float32)
    ref = _dense_reference(kp, 16)
    f = heatmaps.gaussian_factors(kp, 16)
    assert f.shape == (5, 3, 16) and f.dtype == np.float32
    np.testing.assert_allclose(heatmaps.expand_factors(f), ref, atol=1e-6)
    np.testing.assert_allclose(heatmaps.dense_heatmaps(kp, 16), ref, atol=1e-6)
    fj = jax.jit(heatmaps.gaussian_factors, static_argnums=1)(jnp.asarray(kp), 16)
    np.testing.assert_allclose(np.asarray(fj), f, atol=1e-6)
    dj = jax.jit(heatmaps.expand_factors)(jnp.stack([fj, fj]))  # batched
    assert dj.shape == (2, 16, 16, 16, 5)
    np.testing.assert_allclose(np.asarray(dj[1]), ref, atol=1e-6)


def test_decode_off_centre_gaussian_sub_cell():
    grid = 16
    rng = np.random.default_rng(1)
    q = rng.uniform(3, 13, (6, 3))  # grid units, arbitrary sub-cell offsets
    q[0] = [5.5, 7.9, 10.1]
    kp = voxels.from_grid(q, grid).astype(np.float32)
    hm = jnp.asarray(_dense_reference(kp, grid), jnp.float32)
    for method in ("gaussian", "soft"):
        dec = jax.jit(lambda h: heatmaps.decode(h, method=method))(hm)
        err_cells = np.abs(voxels.to_grid(np.asarray(dec), grid) - q).max()
        assert err_cells < 0.1, (method, err_cells)
    batched = jax.vmap(heatmaps.decode)(jnp.stack([hm, hm]))
    assert batched.shape == (2, 6, 3)
    np.testing.assert_allclose(np.asarray(heatmaps.decode(np.asarray(hm))), np.asarray(batched[0]),
                               atol=1e-5)


def test_decode_peak_at_border_stays_finite():
    grid = 8
    kp = voxels.from_grid(np.array([[0.2, 7.8, 4.3]]), grid).astype(np.float32)
    dec = np.asarray(heatmaps.decode(jnp.asarray(heatmaps.dense_heatmaps(kp, grid))))
    assert np.all(np.isfinite(dec))
    assert np.abs(voxels.to_grid(dec, grid) - [0.5, 7.5, 4.3]).max() < 0.1
