"""Rotations: axis-angle <-> matrix (Rodrigues), rotations about z; numpy or jnp (via `xp`).

The jnp paths are differentiable everywhere, the zero rotation included.
"""
import numpy as np

from sgf_jax.geometry._xp import array_namespace


# Levi-Civita symbol, negated: _CROSS[i, j, k] v_k = (v x)_ij, the cross-product matrix of v.
_CROSS = -np.array([[[0, 0, 0], [0, 0, 1], [0, -1, 0]],
                    [[0, 0, -1], [0, 0, 0], [1, 0, 0]],
                    [[0, 1, 0], [-1, 0, 0], [0, 0, 0]]], np.float64)


def _skew(v, xp):
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    return xp.einsum("ijk,...k->...ij", xp.asarray(_CROSS, dtype=v.dtype), v)


def axis_angle_to_matrix(aa, xp=None):
    """(..., 3) axis * angle (rad) -> (..., 3, 3) rotation matrices."""
    xp = xp or array_namespace(aa)
    t2 = xp.sum(aa * aa, axis=-1)[..., None, None]  # (..., 1, 1) angle^2
    small = t2 < 1e-12
    t2s = xp.where(small, 1.0, t2)
    t = xp.sqrt(t2s)
    a = xp.where(small, 1.0 - t2 / 6.0, xp.sin(t) / t)  # sin(t) / t
    b = xp.where(small, 0.5 - t2 / 24.0, (1.0 - xp.cos(t)) / t2s)  # (1 - cos t) / t^2
    # Rodrigues: I + a K + b K^2, with K^2 = aa aa^T - t^2 I for the cross-product matrix K
    outer = aa[..., :, None] * aa[..., None, :]
    return xp.eye(3, dtype=aa.dtype) * (1.0 - b * t2) + a * _skew(aa, xp) + b * outer


def matrix_to_axis_angle(R, xp=None):
    """(..., 3, 3) rotations -> (..., 3) axis * angle, angle in [0, pi] (via Shepperd quaternions)."""
    xp = xp or array_namespace(R)
    r = [[R[..., i, j] for j in range(3)] for i in range(3)]
    cands = xp.stack([
        xp.stack([1 + r[0][0] + r[1][1] + r[2][2], r[2][1] - r[1][2], r[0][2] - r[2][0],
                  r[1][0] - r[0][1]], -1),
        xp.stack([r[2][1] - r[1][2], 1 + r[0][0] - r[1][1] - r[2][2], r[0][1] + r[1][0],
                  r[0][2] + r[2][0]], -1),
        xp.stack([r[0][2] - r[2][0], r[0][1] + r[1][0], 1 - r[0][0] + r[1][1] - r[2][2],
                  r[1][2] + r[2][1]], -1),
        xp.stack([r[1][0] - r[0][1], r[0][2] + r[2][0], r[1][2] + r[2][1],
                  1 - r[0][0] - r[1][1] + r[2][2]], -1),
    ], -2)  # (..., 4, 4): row i = 4 q_i * (w, x, y, z)
    diag = xp.stack([cands[..., i, i] for i in range(4)], -1)  # (..., 4)
    pick = xp.argmax(diag, axis=-1)[..., None, None]
    q = xp.take_along_axis(cands, pick, axis=-2)[..., 0, :]  # (..., 4)
    q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
    q = xp.where(q[..., :1] < 0, -q, q)  # w >= 0 -> angle in [0, pi]
    w, v = q[..., 0], q[..., 1:]
    s2 = xp.sum(v * v, axis=-1)
    small = s2 < 1e-16
    s = xp.sqrt(xp.where(small, 1.0, s2))
    angle = 2.0 * xp.arctan2(s, w)
    scale = xp.where(small, 2.0 / xp.maximum(w, 1e-12), angle / s)
    return v * scale[..., None]


def rot_z(angle, xp=None):
    """(...,) angle (rad) -> (..., 3, 3) rotation about the z (view) axis."""
    xp = xp or array_namespace(angle)
    angle = xp.asarray(angle)
    c, s = xp.cos(angle), xp.sin(angle)
    o, i = xp.zeros_like(c), xp.ones_like(c)
    return xp.stack([xp.stack([c, -s, o], -1), xp.stack([s, c, o], -1),
                     xp.stack([o, o, i], -1)], -2)
