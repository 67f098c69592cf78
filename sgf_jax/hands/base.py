"""The hand-model interface shared by the procedural hand and MANO (docs/interfaces.md, "hands").

A hand model is a pure function of (pose, shape, trans) that works on numpy arrays (data pipeline)
and on jnp arrays (under jit): the same code runs on both through `array_namespace` (`lbs` runs
a compiled loop for numpy, an array form for jnp).
"""
import functools
from typing import Protocol, runtime_checkable

import numpy as np

from sgf_jax.geometry._xp import array_namespace
from sgf_jax.geometry.rotations import axis_angle_to_matrix

__all__ = ["HandModel", "array_namespace", "lbs", "tree_levels"]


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


@functools.lru_cache(maxsize=8)
def tree_levels(parents: tuple[int, ...]):
    """A kinematic tree's joints by depth: (levels, inverse). ``levels``: per depth below the
    root, (its joints, their parents, the parents' positions in level order), level order
    listing the root, then depth 1, 2, ...; ``inverse`` puts level order back into joint order.
    Parents must precede their children (ValueError otherwise)."""
    depth = [0] * len(parents)
    if not parents or parents[0] != -1:
        raise ValueError(f"kinematic tree: parents[0] must be -1 (the root), got {parents[:1]}")
    for k in range(1, len(parents)):
        if not 0 <= parents[k] < k:
            raise ValueError(f"kinematic tree: joint {k}'s parent {parents[k]} does not precede it")
        depth[k] = depth[parents[k]] + 1
    order = sorted(range(len(parents)), key=depth.__getitem__)  # stable: root first
    position = {j: i for i, j in enumerate(order)}
    levels = []
    for d in range(1, max(depth) + 1):
        joints = [k for k in order if depth[k] == d]
        levels.append((np.array(joints), np.array([parents[k] for k in joints]),
                       np.array([position[parents[k]] for k in joints])))
    return tuple(levels), np.argsort(order)


def lbs(v_shaped, joints_rest, pose, weights, parents):
    """Linear blend skinning on the MANO kinematic tree; numpy or jnp.

    numpy inputs run the compiled loop of `hands.lbs_numba` (the synthetic grasp search's hot
    path); jnp inputs this array form, which composes the world transforms a tree level at a time
    (all of a level's joints in one batched product: 3 levels for MANO's 15 finger joints).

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
    parents = tuple(parents.tolist() if isinstance(parents, np.ndarray) else map(int, parents))
    levels, inverse = tree_levels(parents)  # (checks the tree)
    if xp is np:
        from sgf_jax.hands import lbs_numba
        return lbs_numba.lbs(np.asarray(v_shaped), np.asarray(joints_rest), np.asarray(pose),
                             weights, parents)
    return _lbs_levels(xp, v_shaped, joints_rest, pose, weights, levels, inverse)


def _lbs_levels(xp, v_shaped, joints_rest, pose, weights, levels, inverse):
    """`lbs` as whole-array operations in numpy or jnp, tree level by tree level."""
    rot = axis_angle_to_matrix(pose, xp)  # (..., J, 3, 3)
    g_rot, g_t = rot[..., :1, :, :], joints_rest[..., :1, :]  # world transforms in level order
    for joints, parent, at in levels:
        p_rot = g_rot[..., at, :, :]  # (..., n, 3, 3) the parents' world rotations
        offset = joints_rest[..., joints, :] - joints_rest[..., parent, :]  # (..., n, 3)
        g_t = xp.concatenate([g_t, (p_rot @ offset[..., None])[..., 0] + g_t[..., at, :]], axis=-2)
        g_rot = xp.concatenate([g_rot, p_rot @ rot[..., joints, :, :]], axis=-3)
    g_rot, g_t = g_rot[..., inverse, :, :], g_t[..., inverse, :]  # (..., J, 3, 3), (..., J, 3)
    a_t = g_t - xp.einsum("...jab,...jb->...ja", g_rot, joints_rest)  # (..., J, 3)
    batch = g_rot.shape[:-3]
    a = xp.concatenate([g_rot.reshape(batch + (-1, 9)), a_t], axis=-1)  # (..., J, 12)
    blend = xp.asarray(weights, dtype=v_shaped.dtype) @ a  # (..., V, 12) per-vertex [R | t]
    v_rot = blend[..., :9].reshape(blend.shape[:-1] + (3, 3))  # (..., V, 3, 3)
    verts = xp.einsum("...vab,...vb->...va", v_rot, v_shaped) + blend[..., 9:]
    return verts, g_t
