"""Compiled (numba) kernels of the transform chain: point occupancy and dense mesh-surface samples.

The per-example host work of `transforms.make_example` is dominated by two loops over tens of
thousands of points: marking the voxels that points fall in (V_D, and the surface-voxel targets)
and generating the surface samples of the hand and object meshes. In numpy each is a chain of
whole-array passes (index arithmetic, clipping, a scatter, bit packing; per-edge repeats and
per-face-group GEMMs): ~3.3 ms per example at the paper grid, as one pass per point ~0.44 ms
(benchmarks/data.py, V_D + surface-target rows, before / after; benchmarks/README.md). The arithmetic is the numpy one (float32, same operation order where
it matters), so the results are the numpy reference's (tests/data/test_raster.py), and the
output is written bit-packed directly (big-endian along z, as `np.packbits(axis=-1)`).

Compiled on first use and cached on disk next to this file (numba `cache=True`; grain worker
processes load the cache instead of compiling again).
"""
from __future__ import annotations

import numba
import numpy as np

from sgf_jax.geometry.voxels import packed_size

_JIT = dict(nogil=True, cache=True)


@numba.njit(**_JIT)
def _mark_affine(q, M, b, grid, out, out_half):
    """Bit-mark the cells of the points c = q @ M + b (grid units) in out, the flat view of a
    (grid, grid, ceil(grid / 8)) packed grid; out_half (empty or the grid / 2 one) also gets the
    cells of c / 2. A point is in cell floor(c) when 0 <= c < grid on every axis (NaN never is).
    """
    zb, gh = (grid + 7) >> 3, grid >> 1
    zbh = (gh + 7) >> 3
    half = out_half.size > 0
    gf, zero = np.float32(grid), np.float32(0.0)
    m00, m01, m02 = M[0, 0], M[0, 1], M[0, 2]
    m10, m11, m12 = M[1, 0], M[1, 1], M[1, 2]
    m20, m21, m22 = M[2, 0], M[2, 1], M[2, 2]
    b0, b1, b2 = b[0], b[1], b[2]
    for n in range(q.shape[0]):
        x, y, z = np.float32(q[n, 0]), np.float32(q[n, 1]), np.float32(q[n, 2])
        c0 = x * m00 + y * m10 + z * m20 + b0
        c1 = x * m01 + y * m11 + z * m21 + b1
        c2 = x * m02 + y * m12 + z * m22 + b2
        if c0 >= zero and c0 < gf and c1 >= zero and c1 < gf and c2 >= zero and c2 < gf:
            i, j, k = np.uint32(c0), np.uint32(c1), np.uint32(c2)  # floor: c >= 0
            out[(i * grid + j) * zb + (k >> 3)] |= np.uint8(0x80 >> (k & 7))
            if half:  # floor(c / 2) = floor(c) >> 1 for c >= 0 (c / 2 is exact in float)
                i, j, k = i >> 1, j >> 1, k >> 1
                out_half[(i * gh + j) * zbh + (k >> 3)] |= np.uint8(0x80 >> (k & 7))


@numba.njit(**_JIT)
def _mark_cube(p, grid, out):
    """Bit-mark the cells floor((p + 1) * grid / 2) of cube-frame points p (N, 3) float32 in out
    (flat packed grid)."""
    zb = (grid + 7) >> 3
    gf, zero, one = np.float32(grid), np.float32(0.0), np.float32(1.0)
    h = np.float32(grid / 2.0)
    for n in range(p.shape[0]):
        c0, c1, c2 = (p[n, 0] + one) * h, (p[n, 1] + one) * h, (p[n, 2] + one) * h
        if c0 >= zero and c0 < gf and c1 >= zero and c1 < gf and c2 >= zero and c2 < gf:
            i, j, k = np.uint32(c0), np.uint32(c1), np.uint32(c2)
            out[(i * grid + j) * zb + (k >> 3)] |= np.uint8(0x80 >> (k & 7))


@numba.njit(**_JIT)
def _surface_samples(verts, edges, faces, face_edges, spacing, max_steps):
    """Samples of a triangle mesh: the vertices, n_e - 1 points inside each edge (n_e =
    clip(ceil(length / spacing), 1, max_steps)), and the strictly interior points of each face's
    n_f-step barycentric grid (n_f = its edges' largest n_e). See transforms.MeshSampler."""
    num_v, num_e, num_f = verts.shape[0], edges.shape[0], faces.shape[0]
    sp = np.float32(spacing)
    steps = np.empty(num_e, np.int64)
    total = num_v
    for e in range(num_e):
        a, c = edges[e, 0], edges[e, 1]
        d0, d1, d2 = verts[c, 0] - verts[a, 0], verts[c, 1] - verts[a, 1], verts[c, 2] - verts[a, 2]
        s = int(np.ceil(np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) / sp))
        s = min(max(s, 1), max_steps)
        steps[e] = s
        total += s - 1
    face_n = np.empty(num_f, np.int64)
    for f in range(num_f):
        n = max(steps[face_edges[f, 0]], steps[face_edges[f, 1]], steps[face_edges[f, 2]])
        face_n[f] = n
        if n >= 3:
            total += (n - 1) * (n - 2) // 2
    out = np.empty((total, 3), np.float32)
    out[:num_v] = verts
    m = num_v
    for e in range(num_e):
        s = steps[e]
        a, c = edges[e, 0], edges[e, 1]
        for k in range(1, s):
            w = np.float32(k / s)
            for ax in range(3):
                out[m, ax] = verts[a, ax] + (verts[c, ax] - verts[a, ax]) * w
            m += 1
    for f in range(num_f):
        n = face_n[f]
        if n < 3:
            continue
        v0, v1, v2 = faces[f, 0], faces[f, 1], faces[f, 2]
        for i in range(1, n):
            for j in range(1, n - i):
                w0, w1, w2 = np.float32((n - i - j) / n), np.float32(i / n), np.float32(j / n)
                for ax in range(3):
                    out[m, ax] = w0 * verts[v0, ax] + w1 * verts[v1, ax] + w2 * verts[v2, ax]
                m += 1
    return out


def packed_grid(grid: int) -> np.ndarray:
    """An empty bit-packed occupancy grid (grid, grid, ceil(grid / 8)) uint8."""
    return np.zeros((grid, grid, packed_size(grid)), np.uint8)


def occupancy_affine(q, M, b, grid: int, half: bool = False):
    """Packed occupancy of the points q @ M + b at `grid` (and at grid / 2 when half).

    q (N, 3) (any real dtype, e.g. the int16 crop points), M (3, 3), b (3,): grid coordinates.
    Returns one packed grid, or (packed grid, packed half grid) when half.
    """
    if half and grid % 2:
        raise ValueError(f"occupancy_affine: half=True needs an even grid, got {grid}")
    out = packed_grid(grid)
    out_half = packed_grid(grid // 2) if half else np.zeros((0, 0, 0), np.uint8)
    _mark_affine(np.ascontiguousarray(q), np.ascontiguousarray(M, np.float32),
                 np.ascontiguousarray(b, np.float32), grid, out.reshape(-1), out_half.reshape(-1))
    return (out, out_half) if half else out


def occupancy_cube(points, grid: int) -> np.ndarray:
    """Packed occupancy at `grid` of cube-frame points (N, 3) (cell floor((p + 1) grid / 2))."""
    out = packed_grid(grid)
    _mark_cube(np.ascontiguousarray(points, np.float32), grid, out.reshape(-1))
    return out


def surface_samples(verts, edges, faces, face_edges, spacing: float, max_steps: int) -> np.ndarray:
    """(M, 3) float32 dense surface samples of a mesh (see transforms.MeshSampler)."""
    return _surface_samples(np.ascontiguousarray(verts, np.float32), edges, faces, face_edges,
                            float(spacing), int(max_steps))
