"""The compiled kernels of the transform chain against plain numpy references."""
import numpy as np
import pytest

from sgf_jax.data import raster
from sgf_jax.data import transforms as T
from sgf_jax.geometry import icosphere


def _numpy_occupancy(coords, grid):
    """np.packbits of the {0,1} grid of cells floor(c), 0 <= c < grid (NaN dropped)."""
    with np.errstate(invalid="ignore"):
        keep = np.all((coords >= 0) & (coords < grid), axis=1)
    idx = np.floor(coords[keep]).astype(np.int64)
    vox = np.zeros((grid, grid, grid), np.uint8)
    vox[idx[:, 0], idx[:, 1], idx[:, 2]] = 1
    return np.packbits(vox, axis=-1)


@pytest.mark.parametrize("grid", [16, 20, 88])
def test_occupancy_affine_equals_numpy(grid):
    rng = np.random.default_rng(grid)
    q = rng.integers(-32767, 32768, size=(5000, 3)).astype(np.int16)
    A = np.array([[0.9, -0.3, 0.0], [0.3, 0.9, 0.0], [0.0, 0.0, 1.1]], np.float32)
    M = (A.T * np.float32(grid / 2 / 32767)).astype(np.float32)
    b = np.array([grid / 2 + 0.3, grid / 2 - 1.7, grid / 2], np.float32)
    c = q.astype(np.float32) @ M + b  # some points fall outside the grid
    # the kernel's float32 sums run in a fixed order (no FMA); compare away from cell borders
    away = np.all(np.abs(c - np.round(c)) > 1e-3, axis=1)
    full, half = raster.occupancy_affine(q[away], M, b, grid, half=True)
    np.testing.assert_array_equal(full, _numpy_occupancy(c[away], grid))
    np.testing.assert_array_equal(half, _numpy_occupancy(c[away] * np.float32(0.5), grid // 2))
    np.testing.assert_array_equal(raster.occupancy_affine(q[away], M, b, grid), full)


def test_occupancy_affine_half_needs_even_grid():
    with pytest.raises(ValueError, match="even grid"):
        raster.occupancy_affine(np.zeros((1, 3), np.int16), np.eye(3), np.zeros(3), 15, half=True)


def test_occupancy_cube_equals_numpy_and_drops_nan():
    rng = np.random.default_rng(1)
    p = rng.uniform(-1.2, 1.2, size=(4000, 3)).astype(np.float32)
    p[::97, 1] = np.nan
    for grid in (8, 44):
        c = (p + np.float32(1.0)) * np.float32(grid / 2)
        np.testing.assert_array_equal(raster.occupancy_cube(p, grid), _numpy_occupancy(c, grid))
    assert raster.occupancy_cube(np.zeros((0, 3), np.float32), 8).sum() == 0


def _numpy_surface_samples(verts, sampler, spacing):
    """The sample definition of MeshSampler, written out with numpy per edge and per face."""
    out = [verts]
    steps = []
    for a, c in sampler.edges:
        d = verts[c] - verts[a]
        s = int(np.clip(np.ceil(np.sqrt(np.float32((d * d).sum())) / np.float32(spacing)), 1, sampler.max_steps))
        steps.append(s)
        k = np.arange(1, s)
        out.append(verts[a] + d * (k / s).astype(np.float32)[:, None])
    steps = np.array(steps)
    for f, fe in zip(sampler.faces, sampler.face_edges):
        n = steps[fe].max()
        i, j = np.meshgrid(np.arange(1, n), np.arange(1, n), indexing="ij")
        keep = i + j <= n - 1
        w = (np.stack([n - i[keep] - j[keep], i[keep], j[keep]], 1) / n).astype(np.float32)
        out.append(w @ verts[f])
    return np.concatenate(out).astype(np.float32)


@pytest.mark.parametrize("spacing", [0.05, 0.13, 0.4])
def test_surface_samples_equal_numpy_definition(spacing):
    verts, faces = icosphere(1)
    rng = np.random.default_rng(0)
    verts = (verts * rng.uniform(0.5, 2.0, size=(1, 3))).astype(np.float32)  # uneven edges
    sampler = T.MeshSampler(faces, max_steps=16)
    got = sampler(verts, spacing)
    ref = _numpy_surface_samples(verts, sampler, spacing)
    assert got.shape == ref.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)
