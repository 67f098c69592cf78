"""Pinhole camera: depth image -> points, projection, OpenGL <-> OpenCV frames.

Frames are OpenCV (x right, y down, z forward), millimetres. Pixel (u, v) = (column, row), the
pixel centre at integer coordinates (OpenCV convention).
"""
import numpy as np

from sgf_jax.geometry._xp import array_namespace

OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0]).astype(np.float32)


def depth_to_points(depth_mm, K):
    """Back-project every pixel with finite depth > 0.

    Args:
      depth_mm: (H, W) depth in mm (0 or non-finite = missing).
      K: (3, 3) intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].
    Returns:
      (N, 3) float32 points in mm, camera frame, in row-major pixel order.
    """
    depth = np.asarray(depth_mm)
    if depth.ndim != 2:
        raise ValueError(f"depth_mm: expected (H, W), got shape {depth.shape}")
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected (3, 3), got shape {K.shape}")
    valid = depth > 0  # NaN compares False
    valid &= np.isfinite(depth)
    v, u = np.nonzero(valid)  # (N,), (N,) row, column
    out = np.empty((len(u), 3), np.float32)
    z = out[:, 2]
    z[:] = depth[valid]
    out[:, 0] = (u.astype(np.float32) - np.float32(K[0, 2])) * (z * np.float32(1.0 / K[0, 0]))
    out[:, 1] = (v.astype(np.float32) - np.float32(K[1, 2])) * (z * np.float32(1.0 / K[1, 1]))
    return out


def project(points, K):
    """Project camera-frame points (..., 3) to pixels (..., 2) = (u, v); numpy or jnp."""
    xp = array_namespace(points, K)
    K = xp.asarray(K, dtype=points.dtype if hasattr(points, "dtype") else None)
    z = points[..., 2]
    u = K[0, 0] * points[..., 0] / z + K[0, 2]
    v = K[1, 1] * points[..., 1] / z + K[1, 2]
    return xp.stack([u, v], axis=-1)


def gl_to_cv(points):
    """OpenGL (y up, z backward) <-> OpenCV (y down, z forward): negate y and z. Its own inverse."""
    xp = array_namespace(points)
    return points * xp.asarray([1.0, -1.0, -1.0], dtype=points.dtype)
