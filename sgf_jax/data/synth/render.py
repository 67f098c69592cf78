"""Depth rendering: exact visibility by ray casting (Embree via trimesh), sensor-like noise.

Only the rays through the parts' projected bounding boxes are cast (SPEC 10). Depth is the z
coordinate of the first hit (mm, OpenCV camera frame), pixel (u, v) centred at integer
coordinates, so `geometry.camera.depth_to_points` inverts it exactly. An optional table plane is
intersected analytically for every pixel.
"""
import functools
from typing import NamedTuple

import numpy as np
import trimesh

try:  # Embree (embreex, pyproject: x86_64); else trimesh's pure-numpy caster (slow)
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh
except ImportError:  # pragma: no cover
    rtcore_scene = None

LABEL_NONE, LABEL_HAND, LABEL_OBJECT, LABEL_TABLE = 0, 1, 2, 3


class Rendered(NamedTuple):
    """depth (H, W) float32 mm (0 = no surface); label (H, W) uint8 (LABEL_*); cos_incidence
    (H, W) float32 |cos| between the viewing ray and the surface normal (0 where empty)."""
    depth: np.ndarray
    label: np.ndarray
    cos_incidence: np.ndarray


def _rays(K, us, vs):
    d = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us)], -1)
    return d  # (N, 3), z = 1


@functools.lru_cache(maxsize=8)
def _pixel_rays(fx, fy, cx, cy, height, width):
    """(H, W, 3) rays (z = 1) through every pixel centre; cached per camera."""
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = _rays(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), uu, vv)
    rays.setflags(write=False)
    return rays


def _first_hits(verts, faces, dirs):
    """Index of the first triangle hit by each ray from the origin along dirs (N, 3); -1 = miss."""
    if rtcore_scene is None:  # pragma: no cover
        mesh = trimesh.Trimesh(verts, faces, process=False)
        tri = mesh.ray.intersects_first(np.zeros_like(dirs), dirs)
        return np.asarray(tri)
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene=scene, vertices=verts.astype(np.float32),
                 indices=np.asarray(faces, np.int32))
    origins = np.zeros(dirs.shape, np.float32)
    return np.asarray(scene.run(origins, dirs.astype(np.float32)))


def _part_boxes_mask(uvs, height, width):
    """Pixels inside the union of the parts' projected bounding boxes (+1 px): (H, W) bool."""
    mask = np.zeros((height, width), bool)
    for uv in uvs:
        u0, v0 = np.floor(uv.min(0)).astype(int) - 1
        u1, v1 = np.ceil(uv.max(0)).astype(int) + 1
        mask[max(v0, 0):max(v1 + 1, 0), max(u0, 0):max(u1 + 1, 0)] = True
    return mask


def render_depth(parts, K, height, width, table=None, max_range=1500.0, cull=True):
    """Ray-cast a scene of triangle meshes (+ an optional plane).

    Args:
      parts: list of (verts (V, 3) mm camera frame, faces (F, 3), label int).
      K: (3, 3) intrinsics. height, width: image size.
      table: None or (normal (3,), offset) for the plane {p : normal . p = offset}.
      max_range: surfaces farther than this (mm) are not seen.
      cull: cast only the rays through the parts' projected bounding boxes (False: every pixel,
        the same image; a baseline for benchmarks/synth_frames.py).
    Returns:
      Rendered.
    """
    K = np.asarray(K, np.float64)
    depth = np.zeros((height, width), np.float64)
    label = np.zeros((height, width), np.uint8)
    cosi = np.zeros((height, width), np.float64)
    verts = np.concatenate([np.asarray(v, np.float64) for v, _, _ in parts])
    if (verts[:, 2] <= 1.0).any():
        raise ValueError("render_depth: scene vertices must lie in front of the camera (z > 1 mm)")
    offsets = np.cumsum([0] + [len(v) for v, _, _ in parts])
    faces = np.concatenate([np.asarray(f) + o for (_, f, _), o in zip(parts, offsets)])
    face_label = np.concatenate([np.full(len(f), lab, np.uint8) for _, f, lab in parts])
    uv = verts[:, :2] / verts[:, 2:] * K[[0, 1], [0, 1]] + K[[0, 1], [2, 2]]
    if cull:
        mask = _part_boxes_mask(np.split(uv, offsets[1:-1]), height, width)
    else:
        mask = np.ones((height, width), bool)
    vs, us = np.nonzero(mask)
    if len(vs):
        us, vs = us.astype(np.float64), vs.astype(np.float64)
        dirs = _rays(K, us, vs)
        tri = _first_hits(verts, faces, dirs)
        hit = tri >= 0
        ray, tri = np.flatnonzero(hit), tri[hit]
        if len(ray):
            tv = verts[faces[tri]]  # (M, 3, 3)
            n = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
            d = dirs[ray]
            # ray p = z * d (d_z = 1) meets the triangle's plane n . (p - v0) = 0 at depth z
            z = np.einsum("ij,ij->i", n, tv[:, 0]) / np.einsum("ij,ij->i", n, d)
            r, c = vs[ray].astype(int), us[ray].astype(int)
            depth[r, c] = z
            label[r, c] = face_label[tri]
            cosi[r, c] = np.abs(np.einsum("ij,ij->i", n, d)) / np.maximum(
                np.linalg.norm(n, axis=-1) * np.linalg.norm(d, axis=-1), 1e-12)
    if table is not None:
        normal, offset = np.asarray(table[0], np.float64), float(table[1])
        dirs = _pixel_rays(K[0, 0], K[1, 1], K[0, 2], K[1, 2], height, width)  # (H, W, 3)
        denom = dirs @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            z = offset / denom  # ray p = z * dirs hits the plane at depth z
        hit = np.isfinite(z) & (z > 0) & (z < max_range) & ((depth == 0) | (z < depth))
        depth[hit] = z[hit]
        label[hit] = LABEL_TABLE
        cosi[hit] = np.abs(denom[hit]) / np.linalg.norm(dirs[hit], axis=-1)
    far = depth > max_range
    depth[far], label[far], cosi[far] = 0.0, LABEL_NONE, 0.0
    return Rendered(depth.astype(np.float32), label, cosi.astype(np.float32))


def sensor_noise(rng, rendered, cfg):
    """Depth-camera artefacts on a clean rendering -> (H, W) float32 depth, 0 = missing.

    Gaussian noise (cfg.noise_std_mm), missing pixels at depth edges (a jump above
    cfg.edge_threshold_mm to a 4-neighbour or a missing neighbour: dropped with
    cfg.edge_drop_prob), at grazing angles (beyond cfg.grazing_deg always, ramping in over the 10
    degrees before), and at random (cfg.dropout_prob).
    """
    depth = rendered.depth.astype(np.float64)
    valid = depth > 0
    rows, cols = np.nonzero(valid.any(1))[0], np.nonzero(valid.any(0))[0]
    if len(rows) == 0:
        return rendered.depth.copy()
    r0, r1 = max(rows[0] - 1, 0), rows[-1] + 2
    c0, c1 = max(cols[0] - 1, 0), cols[-1] + 2
    d = depth[r0:r1, c0:c1]  # work on the occupied window only
    ok = d > 0
    pad = np.pad(d, 1, mode="edge")
    pok = np.pad(ok, 1, mode="constant", constant_values=True)
    edge = np.zeros_like(ok)
    for dr, dc in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dr:dr + d.shape[0], dc:dc + d.shape[1]]
        nok = pok[dr:dr + d.shape[0], dc:dc + d.shape[1]]
        edge |= (~nok) | (np.abs(nb - d) > cfg.edge_threshold_mm)
    edge &= ok
    cos_max = np.cos(np.deg2rad(cfg.grazing_deg))
    cos_ramp = np.cos(np.deg2rad(cfg.grazing_deg - 10.0))
    ci = rendered.cos_incidence[r0:r1, c0:c1]
    p_graze = np.clip((cos_ramp - ci) / (cos_ramp - cos_max), 0.0, 1.0)
    p_edge = edge * cfg.edge_drop_prob
    # independent causes, one uniform draw: P(kept) = (1 - p_edge)(1 - p_graze)(1 - p_dropout)
    p_keep = (1.0 - p_edge) * (1.0 - p_graze) * (1.0 - cfg.dropout_prob)
    drop = rng.random(d.shape, dtype=np.float32) >= p_keep
    noisy = d + cfg.noise_std_mm * rng.standard_normal(d.shape, dtype=np.float32)
    out = np.zeros_like(depth)
    out[r0:r1, c0:c1] = np.where(ok & ~drop, noisy, 0.0)
    return out.astype(np.float32)
