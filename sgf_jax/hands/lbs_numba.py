"""Linear blend skinning for numpy arrays, compiled (numba): the hot loop of the synthetic grasp
search, which skins the hand ~30 times per frame (data/synth/grasp._close).

`hands.base.lbs` calls this for numpy inputs; jnp inputs (under jit, differentiable) take the
array form in base.py. The same formulas as that form (equal to ~1e-13 mm in float64, sums in
another order): Rodrigues as in `geometry.rotations.axis_angle_to_matrix`, the world transforms
composed parent first, a vertex's [R | t] blended from its joints' (zero weights skipped: a
procedural-hand vertex has at most two). tests/hands/test_lbs.py checks both against a homogeneous-transform chain;
`python benchmarks/hand_lbs.py` times them (~40 numpy calls of a few microseconds each against
one loop over 780 vertices).

Compiled on first use and cached on disk next to this file (numba `cache=True`; grain worker
processes load the cache).
"""
from __future__ import annotations

import functools
import math

import numba
import numpy as np


@numba.njit(nogil=True, cache=True)
def _skin(v_shaped, joints_rest, pose, weights, parents, verts, joints):
    """v_shaped (B, V, 3), joints_rest (B, J, 3), pose (B, J, 3), weights (V, J), parents (J,)
    -> verts (B, V, 3), joints (B, J, 3), written in place."""
    B, V = v_shaped.shape[0], v_shaped.shape[1]
    J = parents.shape[0]
    rot = np.empty((J, 3, 3), v_shaped.dtype)
    A = np.empty((J, 3, 4), v_shaped.dtype)  # world [R | t] of each joint, rest pose removed
    T = np.empty((3, 4), v_shaped.dtype)
    for b in range(B):
        for k in range(J):  # Rodrigues: I (1 - c t^2) + a K + c aa aa^T, c = (1 - cos t) / t^2
            x, y, z = pose[b, k, 0], pose[b, k, 1], pose[b, k, 2]
            t2 = x * x + y * y + z * z
            if t2 < 1e-12:
                a, c = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
            else:
                t = math.sqrt(t2)
                a, c = math.sin(t) / t, (1.0 - math.cos(t)) / t2
            d = 1.0 - c * t2
            rot[k, 0, 0], rot[k, 0, 1], rot[k, 0, 2] = d + c * x * x, -a * z + c * x * y, a * y + c * x * z
            rot[k, 1, 0], rot[k, 1, 1], rot[k, 1, 2] = a * z + c * y * x, d + c * y * y, -a * x + c * y * z
            rot[k, 2, 0], rot[k, 2, 1], rot[k, 2, 2] = -a * y + c * z * x, a * x + c * z * y, d + c * z * z
        for k in range(J):  # world transforms, parents before children
            p = parents[k]
            for i in range(3):
                if p < 0:
                    for m in range(3):
                        A[k, i, m] = rot[k, i, m]
                    joints[b, k, i] = joints_rest[b, k, i]
                else:
                    for m in range(3):
                        A[k, i, m] = (A[p, i, 0] * rot[k, 0, m] + A[p, i, 1] * rot[k, 1, m]
                                      + A[p, i, 2] * rot[k, 2, m])
                    joints[b, k, i] = (A[p, i, 0] * (joints_rest[b, k, 0] - joints_rest[b, p, 0])
                                       + A[p, i, 1] * (joints_rest[b, k, 1] - joints_rest[b, p, 1])
                                       + A[p, i, 2] * (joints_rest[b, k, 2] - joints_rest[b, p, 2])
                                       + joints[b, p, i])
        for k in range(J):  # t = posed joint - R @ rest joint
            for i in range(3):
                A[k, i, 3] = joints[b, k, i] - (A[k, i, 0] * joints_rest[b, k, 0]
                                                + A[k, i, 1] * joints_rest[b, k, 1]
                                                + A[k, i, 2] * joints_rest[b, k, 2])
        for v in range(V):
            T[:] = 0.0
            for j in range(J):
                w = weights[v, j]
                if w != 0.0:
                    for i in range(3):
                        for m in range(4):
                            T[i, m] += w * A[j, i, m]
            for i in range(3):
                verts[b, v, i] = (T[i, 0] * v_shaped[b, v, 0] + T[i, 1] * v_shaped[b, v, 1]
                                  + T[i, 2] * v_shaped[b, v, 2] + T[i, 3])


@functools.lru_cache(maxsize=8)
def _parents_array(parents: tuple[int, ...]) -> np.ndarray:
    return np.array(parents, np.int64)


def lbs(v_shaped, joints_rest, pose, weights, parents: tuple[int, ...]):
    """`hands.base.lbs` for numpy arrays (same arguments and results; batch axes broadcast);
    ``parents`` a tuple, checked by the caller (base.tree_levels)."""
    dt = np.result_type(v_shaped.dtype, joints_rest.dtype, pose.dtype, np.float32)
    shapes = v_shaped.shape[:-2], joints_rest.shape[:-2], pose.shape[:-2]
    batch = shapes[0] if shapes[0] == shapes[1] == shapes[2] else np.broadcast_shapes(*shapes)
    V, J = v_shaped.shape[-2], joints_rest.shape[-2]

    def flat(a, n):
        if a.shape[:-2] != batch:
            a = np.broadcast_to(a, batch + (n, 3))
        return np.ascontiguousarray(a, dt).reshape(-1, n, 3)

    v, j = flat(v_shaped, V), flat(joints_rest, J)
    verts, joints = np.empty_like(v), np.empty_like(j)
    _skin(v, j, flat(pose, J), np.ascontiguousarray(weights), _parents_array(parents), verts, joints)
    return verts.reshape(batch + (V, 3)), joints.reshape(batch + (J, 3))
