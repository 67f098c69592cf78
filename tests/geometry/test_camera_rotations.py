import jax
import jax.numpy as jnp
import numpy as np

from sgf_jax.geometry import camera, rotations

K = np.array([[614.6, 0, 320.1], [0, 615.2, 238.7], [0, 0, 1]], np.float32)


def test_project_depth_to_points_roundtrip():
    rng = np.random.default_rng(0)
    depth = rng.uniform(300, 800, (48, 64)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.2] = 0
    depth[0, 0] = np.nan
    pts = camera.depth_to_points(depth, K)
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0))
    assert pts.shape == (len(u), 3) and pts.dtype == np.float32
    uv = camera.project(pts, K)
    np.testing.assert_allclose(uv, np.stack([u, v], -1), atol=1e-3)
    np.testing.assert_allclose(pts[:, 2], depth[v, u])
    uvj = jax.jit(camera.project)(jnp.asarray(pts), jnp.asarray(K))
    np.testing.assert_allclose(np.asarray(uvj), uv, atol=1e-3)


def test_gl_cv_flip_is_involution():
    p = np.array([[1.0, 2.0, -3.0]], np.float32)
    np.testing.assert_array_equal(camera.gl_to_cv(p), p @ camera.OPENGL_TO_OPENCV)
    np.testing.assert_array_equal(camera.gl_to_cv(camera.gl_to_cv(p)), p)


def test_axis_angle_roundtrip_numpy_and_jnp():
    rng = np.random.default_rng(0)
    axis = rng.normal(size=(50, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0, np.pi - 1e-3, (50, 1))
    aa = axis * angle
    aa[0] = 0
    aa[1] = [np.pi - 1e-4, 0, 0]
    R = rotations.axis_angle_to_matrix(aa)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1, atol=1e-9)
    np.testing.assert_allclose(rotations.matrix_to_axis_angle(R), aa, atol=1e-6)
    Rj = rotations.axis_angle_to_matrix(jnp.asarray(aa, jnp.float32))
    np.testing.assert_allclose(np.asarray(Rj), R, atol=1e-5)
    g = jax.grad(lambda a: rotations.axis_angle_to_matrix(a).sum())(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(rotations.rot_z(np.pi / 2) @ [1.0, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rotations.rot_z(0.3), rotations.axis_angle_to_matrix(
        np.array([0, 0, 0.3])), atol=1e-12)
