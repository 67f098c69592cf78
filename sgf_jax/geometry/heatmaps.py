"""Keypoint heatmaps (SPEC 1): separable 3-D Gaussians on cell centres, and decoding.

Target per keypoint q (grid units): H[x, y, z] = exp(-|(x, y, z) + 0.5 - q|^2 / (2 sigma^2)), peak 1,
not normalised. It factorises as gx[x] gy[y] gz[z], so a target travels as (3, grid) numbers per
keypoint and is expanded to the dense grid on the device.
"""
import numpy as np

from sgf_jax.geometry._xp import array_namespace
from sgf_jax.geometry.voxels import from_grid, to_grid

SIGMA = 1.7  # cells


def gaussian_factors(kp_norm, grid: int, sigma: float = SIGMA):
    """Per-axis 1-D Gaussians (K, 3) cube-frame keypoints -> (K, 3, grid) float32; numpy or jnp."""
    xp = array_namespace(kp_norm)
    q = to_grid(xp.asarray(kp_norm, xp.float32), grid)  # (..., K, 3) grid units
    centres = xp.arange(grid, dtype=xp.float32) + 0.5  # (grid,)
    d = centres - q[..., None]  # (..., K, 3, grid)
    return xp.exp(-(d * d) / xp.float32(2.0 * sigma * sigma)).astype(xp.float32)


def expand_factors(f):
    """(..., K, 3, g) factors -> (..., g, g, g, K) dense heatmaps; numpy or jnp."""
    xp = array_namespace(f)
    return xp.einsum("...kx,...ky,...kz->...xyzk", f[..., 0, :], f[..., 1, :], f[..., 2, :])


def dense_heatmaps(kp_norm, grid: int, sigma: float = SIGMA):
    """(K, 3) cube-frame keypoints -> (grid, grid, grid, K) float32 dense targets."""
    return expand_factors(gaussian_factors(kp_norm, grid, sigma))


def decode(hm, method: str = "gaussian", window: int = 4):
    """Heatmaps (..., g, g, g, K) -> (..., K, 3) cube-frame keypoints; jnp (jit/vmap) or numpy.

    The argmax cell, refined to sub-cell accuracy:
      'gaussian': per axis, a parabola through the log values at the argmax and its two neighbours
        (exact for a Gaussian peak; values are clamped at 1e-6 before the log, offsets to +-1 cell);
      'soft': soft-argmax of the clipped-positive values in a (2 window + 1)^3 cube around it
        (more robust to noisy predictions, slightly biased toward the cell centre).
    """
    xp = array_namespace(hm)
    g = hm.shape[-2]
    if not (hm.shape[-4] == hm.shape[-3] == g):
        raise ValueError(f"hm: expected (..., g, g, g, K), got {hm.shape}")
    lead, k = hm.shape[:-4], hm.shape[-1]
    vol = xp.moveaxis(hm, -1, -4).reshape(-1, g ** 3)  # (M, g^3), M = prod(lead) * K
    best = xp.argmax(vol, axis=-1)  # (M,)
    cell = xp.stack([best // (g * g), (best // g) % g, best % g], axis=-1)  # (M, 3)
    if method == "gaussian":
        offset = _log_parabola(vol, cell, g, xp)
    elif method == "soft":
        offset = _soft_window(vol, cell, g, window, xp)
    else:
        raise ValueError(f"method: expected 'gaussian' or 'soft', got {method!r}")
    q = cell.astype(xp.float32) + 0.5 + offset  # (M, 3) grid units
    return from_grid(q, g).reshape(*lead, k, 3)


def _flat(cells, g):
    """(..., 3) int cells -> (...,) flat indices."""
    return (cells[..., 0] * g + cells[..., 1]) * g + cells[..., 2]


def _log_parabola(vol, cell, g, xp):
    """Per-axis sub-cell offsets (M, 3) from log values at cell - e_a, cell, cell + e_a."""
    eye = xp.eye(3, dtype=cell.dtype)  # (3, 3)
    lo = cell[:, None, :] - eye  # (M, 3, 3): neighbour below along each axis
    hi = cell[:, None, :] + eye
    inside = (cell > 0) & (cell < g - 1)  # (M, 3): both neighbours exist
    idx = xp.concatenate([_flat(xp.clip(lo, 0, g - 1), g), _flat(xp.clip(hi, 0, g - 1), g),
                          _flat(cell, g)[:, None]], axis=-1)  # (M, 7)
    vals = xp.log(xp.maximum(xp.take_along_axis(vol, idx, axis=-1), 1e-6))  # (M, 7)
    l_lo, l_hi, l_0 = vals[:, :3], vals[:, 3:6], vals[:, 6:]
    curv = l_lo - 2.0 * l_0 + l_hi  # < 0 at a strict maximum
    safe = inside & (curv < -1e-9)
    offset = 0.5 * (l_lo - l_hi) / xp.where(safe, curv, -1.0)
    return xp.where(safe, xp.clip(offset, -1.0, 1.0), 0.0).astype(xp.float32)


def _soft_window(vol, cell, g, r, xp):
    """Soft-argmax offsets (M, 3) of max(h, 0) in a (2r+1)^3 window (cells outside the grid skipped)."""
    ax = np.arange(-r, r + 1)
    offs = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)  # (W, 3)
    offs = xp.asarray(offs, dtype=cell.dtype)
    cells = cell[:, None, :] + offs  # (M, W, 3)
    inside = xp.all((cells >= 0) & (cells < g), axis=-1)  # (M, W)
    w = xp.take_along_axis(vol, _flat(xp.clip(cells, 0, g - 1), g), axis=-1)  # (M, W)
    w = xp.where(inside, xp.maximum(w, 0.0), 0.0)
    total = xp.sum(w, axis=-1, keepdims=True)
    mean = (w[..., None] * offs.astype(xp.float32)).sum(axis=1) / xp.maximum(total, 1e-12)
    return mean.astype(xp.float32)
