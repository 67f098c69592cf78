"""The hand-model interface shared by the procedural hand and MANO (docs/interfaces.md, "hands").

A hand model is a pure function of (pose, shape, trans) that works on numpy arrays (data pipeline)
and on jnp arrays (under jit): the same code runs on both through `array_namespace`.
"""
from typing import Protocol, runtime_checkable

import numpy as np

from sgf_jax.geometry._xp import array_namespace
from sgf_jax.geometry.rotations import axis_angle_to_matrix

__all__ = ["HandModel", "array_namespace", "lbs"]


@runtime_checkable
class HandModel(Protocol):
    """A right (or left) hand posed by MANO-style parameters.

    Attributes:
      name: registry name ('procedural', 'mano').
      num_verts: V.
      faces: (F, 3) int32 triangles, outward winding.
      template_verts: (V, 3) float32 mm, the rest pose at shape 0 (positional embedding input).
      joint_regressor: (16, V) float32; joints16 = joint_regressor @ verts (rest or posed).
      num_betas: length of the shape vector.
    """

    name: str
    num_verts: int
    faces: np.ndarray
    template_verts: np.ndarray
    joint_regressor: np.ndarray
    num_betas: int

    def __call__(self, pose, shape, trans):
        """pose (..., 48) axis-angle rad (root first, MANO tree), shape (..., num_betas),
        trans (..., 3) mm -> (verts (..., V, 3) mm, joints (..., 21, 3) mm canonical order)."""
        ...


def lbs(v_shaped, joints_rest, pose, weights, parents):
    """Linear blend skinning on the MANO kinematic tree; numpy or jnp (same code).

    Args:
      v_shaped: (..., V, 3) rest-pose vertices (shape applied).
      joints_rest: (..., J, 3) rest-pose joint positions.
      pose: (..., J, 3) axis-angle per joint, in the rest frame's axes (root first, as MANO).
      weights: (V, J) skinning weights, rows summing to 1.
      parents: length-J sequence of parent indices (parents[0] = -1), parents before children.
    Returns:
      verts (..., V, 3), joints (..., J, 3) posed (the root rotates about joints_rest[0]).
    """
    xp = array_namespace(v_shaped, joints_rest, pose)
    rot = axis_angle_to_matrix(pose, xp)  # (..., J, 3, 3)
    g_rot, g_t = [rot[..., 0, :, :]], [joints_rest[..., 0, :]]
    for k in range(1, len(parents)):
        p = int(parents[k])
        g_rot.append(g_rot[p] @ rot[..., k, :, :])
        offset = joints_rest[..., k, :] - joints_rest[..., p, :]  # (..., 3)
        g_t.append((g_rot[p] @ offset[..., None])[..., 0] + g_t[p])
    g_rot = xp.stack(g_rot, axis=-3)  # (..., J, 3, 3)
    g_t = xp.stack(g_t, axis=-2)  # (..., J, 3) posed joints
    a_t = g_t - (g_rot @ joints_rest[..., None])[..., 0]  # (..., J, 3)
    batch = g_rot.shape[:-3]
    a = xp.concatenate([g_rot.reshape(batch + (-1, 9)), a_t], axis=-1)  # (..., J, 12)
    blend = xp.asarray(weights, dtype=v_shaped.dtype) @ a  # (..., V, 12) per-vertex [R | t]
    v_rot = blend[..., :9].reshape(blend.shape[:-1] + (3, 3))  # (..., V, 3, 3)
    verts = (v_rot @ v_shaped[..., None])[..., 0] + blend[..., 9:]
    return verts, g_t
