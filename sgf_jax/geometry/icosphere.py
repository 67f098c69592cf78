"""Unit icosphere template (SPEC 5): level 4 = 2562 vertices / 5120 faces."""
import functools

import numpy as np
import trimesh


@functools.lru_cache(maxsize=None)
def _icosphere(level: int):
    mesh = trimesh.creation.icosphere(subdivisions=level, radius=1.0)
    verts = np.asarray(mesh.vertices, np.float64)
    verts /= np.linalg.norm(verts, axis=-1, keepdims=True)
    return verts.astype(np.float32), np.asarray(mesh.faces, np.int32)


def icosphere(level: int = 4):
    """-> (verts (V, 3) float32 on the unit sphere, faces (F, 3) int32, outward winding).

    V = 10 * 4^level + 2, F = 20 * 4^level (trimesh's subdivision, so vertex order matches
    trimesh.creation.icosphere).
    """
    if not (isinstance(level, (int, np.integer)) and 0 <= level <= 7):
        raise ValueError(f"level: expected an int in [0, 7], got {level!r}")
    verts, faces = _icosphere(int(level))
    return verts.copy(), faces.copy()
