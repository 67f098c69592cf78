"""Object bounding boxes as 8 corners (SPEC: the object pose): their symmetries and a corner error
that does not count them.

A box looks the same after a half turn (180 deg) about any of its three axes through its centre,
so for a symmetric object (a can, a ball, a box) no depth map tells which corner is which up to
these turns: the fixed corner order of a dataset (HO-3D's objCorners3DRest, our x-major
CORNER_SIGNS) is unobservable there, and a corner error in that order counts the ambiguity as
error. The identity and the three half turns (the Klein four-group, the rotations every box has;
a cube has 24) give `symmetric_corner_error`, the smallest mean corner distance over the four
relabellings of the ground-truth box. Works for any corner order: the box's axes and the
relabellings are found from the corners themselves. numpy or jnp (jittable).
"""
from __future__ import annotations

import itertools

import numpy as np

from sgf_jax.geometry._xp import array_namespace


def _unit(v, xp, eps=1e-9):
    return v / xp.maximum(xp.linalg.norm(v, axis=-1, keepdims=True), eps)


_TRIPLES = tuple(itertools.combinations(range(7), 3))  # (35, 3): candidate edge triples at corner 0


def box_axes(corners):
    """(..., 8, 3) box corners (any order) -> (..., 3, 3) orthonormal rows: the box's axes.

    From corner 0 the other seven are e1, e2, e3, their pairwise sums and e1 + e2 + e3 (the body
    diagonal, the farthest); the edges are the one triple of them that is mutually orthogonal and
    sums to the diagonal (lengths alone do not tell: a face diagonal can be shorter than an edge).
    The longest edge gives the first axis, the next (orthogonalised) the second, their cross
    product the third, so a flat box (one extent 0) still gets three axes.
    """
    xp = array_namespace(corners)
    v = corners[..., 1:, :] - corners[..., :1, :]                                   # (..., 7, 3)
    length = xp.linalg.norm(v, axis=-1)                                             # (..., 7)
    diag = xp.take_along_axis(v, xp.argmax(length, axis=-1)[..., None, None], axis=-2)[..., 0, :]
    u = _unit(v, xp)
    cos = xp.abs((u[..., :, None, :] * u[..., None, :, :]).sum(-1))                  # (..., 7, 7)
    t = np.array(_TRIPLES)
    score = (cos[..., t[:, 0], t[:, 1]] + cos[..., t[:, 0], t[:, 2]] + cos[..., t[:, 1], t[:, 2]]
             + xp.linalg.norm(v[..., t[:, 0], :] + v[..., t[:, 1], :] + v[..., t[:, 2], :]
                              - diag[..., None, :], axis=-1)
             / xp.maximum(xp.linalg.norm(diag, axis=-1), 1e-9)[..., None])          # (..., 35)
    best = xp.asarray(t)[xp.argmin(score, axis=-1)]                                 # (..., 3)
    edges = xp.take_along_axis(v, best[..., None], axis=-2)                         # (..., 3, 3)
    by_length = xp.argsort(-xp.linalg.norm(edges, axis=-1), axis=-1)
    edges = xp.take_along_axis(edges, by_length[..., None], axis=-2)
    a1 = _unit(edges[..., 0, :], xp)
    e2 = edges[..., 1, :]
    a2 = _unit(e2 - (e2 * a1).sum(-1, keepdims=True) * a1, xp)
    a3 = xp.cross(a1, a2)
    return xp.stack([a1, a2, a3], axis=-2)


def half_turn_permutations(corners):
    """(..., 8, 3) box corners -> (..., 4, 8) int: row 0 the identity, rows 1-3 the half turns
    about the box's axes; entry [k, i] is the corner that corner i lands on under turn k."""
    xp = array_namespace(corners)
    center = corners.mean(-2, keepdims=True)
    d = corners - center                                                            # (..., 8, 3)
    axes = box_axes(corners)                                                        # (..., 3, 3)
    # a half turn about unit axis a: p -> 2 (p . a) a - p (about the centre)
    proj = (d[..., None, :, :] * axes[..., :, None, :]).sum(-1, keepdims=True)      # (..., 3, 8, 1)
    turned = 2.0 * proj * axes[..., :, None, :] - d[..., None, :, :]                # (..., 3, 8, 3)
    gap = xp.linalg.norm(turned[..., :, :, None, :] - d[..., None, None, :, :], axis=-1)
    perms = xp.argmin(gap, axis=-1)                                                 # (..., 3, 8)
    ident = xp.broadcast_to(xp.arange(8), perms.shape[:-2] + (1, 8))
    return xp.concatenate([ident.astype(perms.dtype), perms], axis=-2)


def symmetric_corner_error(gt, pred):
    """(..., 8, 3) ground-truth and predicted corners -> (...,): the smallest mean Euclidean corner
    distance over the identity and the box's three half turns (module docstring); same unit."""
    xp = array_namespace(gt, pred)
    perms = half_turn_permutations(gt)                                              # (..., 4, 8)
    relabelled = xp.take_along_axis(gt[..., None, :, :], perms[..., None], axis=-2)  # (..., 4, 8, 3)
    err = xp.linalg.norm(pred[..., None, :, :] - relabelled, axis=-1).mean(-1)      # (..., 4)
    return err.min(-1)
