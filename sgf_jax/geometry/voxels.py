"""Cube crop, normalisation and binary voxelisation (SPEC 1).

Cube frame: p' = (p - c) / (cube / 2), so the crop is [-1, 1)^3. Grid frame: g = (p' + 1) / 2 * grid,
voxel i spans [i, i + 1) and has its centre at i + 0.5. Voxel arrays are indexed [x, y, z].
Bit packing is along z, big-endian bit order (np.packbits default); a grid that is not a multiple
of 8 is padded to ceil(grid / 8) bytes.
"""
import jax.numpy as jnp
import numpy as np

from sgf_jax.geometry._xp import array_namespace


def normalize(p_mm, center_mm, cube_mm):
    """Camera-frame mm (..., 3) -> cube frame: (p - c) / (cube / 2)."""
    return (p_mm - center_mm) / (cube_mm / 2.0)


def denormalize(p_norm, center_mm, cube_mm):
    """Cube frame (..., 3) -> camera-frame mm; the inverse of `normalize`."""
    return p_norm * (cube_mm / 2.0) + center_mm


def to_grid(p_norm, grid):
    """Cube frame [-1, 1) -> grid units [0, grid)."""
    return (p_norm + 1.0) * (grid / 2.0)


def from_grid(g, grid):
    """Grid units -> cube frame; the inverse of `to_grid`."""
    return g * (2.0 / grid) - 1.0


def crop(points_mm, center_mm, cube_mm):
    """Points (N, 3) mm -> (N', 3) float32 cube-frame points strictly inside [-1, 1)^3."""
    p = normalize(np.asarray(points_mm, np.float32), np.asarray(center_mm, np.float32),
                  np.float32(cube_mm))
    inside = np.all((p >= -1.0) & (p < 1.0), axis=-1)
    return p[inside]


def voxel_indices(points_norm, grid):
    """Cube-frame points (N, 3) -> (N, 3) int32 voxel indices (may lie outside [0, grid))."""
    xp = array_namespace(points_norm)
    return xp.floor(to_grid(points_norm, grid)).astype(xp.int32)


def voxelize(points_norm, grid):
    """Binary occupancy (grid, grid, grid) uint8 of cube-frame points (N, 3) (numpy).

    Points outside [-1, 1)^3 are dropped.
    """
    idx = voxel_indices(np.asarray(points_norm, np.float32), grid)  # (N, 3)
    idx = idx[np.all((idx >= 0) & (idx < grid), axis=-1)]
    vox = np.zeros(grid * grid * grid, np.uint8)
    vox[(idx[:, 0] * grid + idx[:, 1]) * grid + idx[:, 2]] = 1
    return vox.reshape(grid, grid, grid)


def voxelize_jnp(points_norm, grid: int, mask=None):
    """`voxelize` in jnp, jit/vmap friendly; `mask` (N,) bool drops padded points.

    Returns (grid, grid, grid) uint8.
    """
    idx = voxel_indices(jnp.asarray(points_norm), grid)  # (N, 3)
    valid = jnp.all((idx >= 0) & (idx < grid), axis=-1)
    if mask is not None:
        valid = valid & mask
    flat = (idx[:, 0] * grid + idx[:, 1]) * grid + idx[:, 2]
    flat = jnp.where(valid, flat, grid ** 3)  # out of range -> dropped
    vox = jnp.zeros(grid ** 3, jnp.uint8).at[flat].set(1, mode="drop")
    return vox.reshape(grid, grid, grid)


def packed_size(grid: int) -> int:
    """Bytes per z-row of a packed grid: ceil(grid / 8)."""
    return (grid + 7) // 8


def pack_bits(vox):
    """(..., g, g, g) {0,1} -> (..., g, g, ceil(g/8)) uint8, packed along z; numpy or jnp."""
    xp = array_namespace(vox)
    return xp.packbits(vox.astype(xp.uint8), axis=-1)


def unpack_bits(packed, grid: int):
    """(..., g, g, ceil(g/8)) uint8 -> (..., g, g, g) uint8 {0,1}; numpy or jnp."""
    xp = array_namespace(packed)
    if packed.shape[-1] != packed_size(grid):
        raise ValueError(f"packed: last axis {packed.shape[-1]} != ceil({grid}/8)")
    return xp.unpackbits(packed, axis=-1, count=grid)
