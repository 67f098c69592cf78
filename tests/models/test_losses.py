"""Losses against small numpy references."""
import jax
import jax.numpy as jnp
import numpy as np

from sgf_jax.geometry.icosphere import icosphere
from sgf_jax.models import losses

rng = np.random.default_rng(0)


def test_heatmap_mse_and_mask():
    p, t = rng.normal(size=(3, 4, 4, 4, 2)), rng.normal(size=(3, 4, 4, 4, 2))
    np.testing.assert_allclose(losses.heatmap_mse(p, t), np.mean((p - t) ** 2), rtol=1e-5)
    m = np.array([1.0, 0.0, 1.0])
    per = ((p - t) ** 2).reshape(3, -1).mean(-1)
    np.testing.assert_allclose(losses.heatmap_mse(p, t, m), (per[0] + per[2]) / 2, rtol=1e-5)


def test_voxel_bce_matches_reference_and_is_stable():
    x = rng.normal(size=(2, 3, 3, 3, 2)) * 4
    y = (rng.uniform(size=x.shape) > 0.7).astype(np.float64)
    s = 1 / (1 + np.exp(-x))
    ref = np.mean(-(5.0 * y * np.log(s) + (1 - y) * np.log(1 - s)))
    np.testing.assert_allclose(losses.voxel_bce(x, y, pos_weight=5.0), ref, rtol=1e-5)
    big = jnp.array([[-200.0, 200.0]])
    val, grad = jax.value_and_grad(lambda z: losses.voxel_bce(z, jnp.array([[1.0, 0.0]]), 3.0))(big)
    assert np.isfinite(val) and np.all(np.isfinite(grad))
    np.testing.assert_allclose(val, (3.0 * 200 + 200) / 2, rtol=1e-5)


def test_vertex_mse_and_shape_loss():
    p, t = rng.normal(size=(2, 7, 3)), rng.normal(size=(2, 7, 3))
    ref = np.mean(np.sum((p - t) ** 2, -1).sum(-1) / 7)
    np.testing.assert_allclose(losses.vertex_mse(p, t), ref, rtol=1e-5)
    q, u = rng.normal(size=(2, 5, 3)), rng.normal(size=(2, 5, 3))
    out = {"hand_verts": p, "hand_verts_refined": p * 0.5, "obj_verts": q, "obj_verts_refined": q}
    total, parts = losses.shape_loss(out, t, u)
    assert set(parts) == {"hand", "hand_refined", "obj", "obj_refined"}
    np.testing.assert_allclose(total, ref + losses.vertex_mse(p * 0.5, t) + 2 * losses.vertex_mse(q, u),
                               rtol=1e-5)


def _chamfer_reference(p, t):
    d2 = np.sum((p[:, :, None] - t[:, None]) ** 2, -1)  # (B, N, M)
    return d2.min(2).mean(1) + d2.min(1).mean(1)


def test_vertex_chamfer_matches_brute_force_and_ignores_vertex_order():
    p, t = rng.normal(size=(3, 9, 3)), rng.normal(size=(3, 5, 3))
    np.testing.assert_allclose(losses.vertex_chamfer(p, t), _chamfer_reference(p, t).mean(), rtol=1e-5)
    m = np.array([0.0, 1.0, 1.0])
    np.testing.assert_allclose(losses.vertex_chamfer(p, t, m), _chamfer_reference(p, t)[1:].mean(),
                               rtol=1e-5)
    shuffled = p[:, rng.permutation(9)]
    val, grad = jax.value_and_grad(losses.vertex_chamfer)(jnp.asarray(shuffled), jnp.asarray(p))
    assert float(val) < 1e-10 and float(jnp.abs(grad).max()) < 1e-5
    assert float(losses.vertex_mse(shuffled, p)) > 0.5  # the per-vertex loss is not blind to it


def test_vertex_chamfer_gradient_is_that_of_the_nearest_pairs():
    """d/dp_i = 2 (p_i - t_nn(i)) / N + sum over the t_j whose nearest is p_i of 2 (p_i - t_j) / M;
    checked against numpy, and against central differences (the pairs don't change under eps)."""
    p, t = rng.normal(size=(1, 6, 3)), rng.normal(size=(1, 4, 3))
    grad = np.asarray(jax.grad(losses.vertex_chamfer)(jnp.asarray(p), jnp.asarray(t)))
    d2 = np.sum((p[0, :, None] - t[0, None]) ** 2, -1)
    want = 2 * (p[0] - t[0][d2.argmin(1)]) / 6
    for j, i in enumerate(d2.argmin(0)):
        want[i] += 2 * (p[0, i] - t[0, j]) / 4
    np.testing.assert_allclose(grad[0], want, rtol=1e-4, atol=1e-6)
    eps = 1e-3
    for i, c in [(0, 0), (3, 2), (5, 1)]:
        hi, lo = p.copy(), p.copy()
        hi[0, i, c] += eps
        lo[0, i, c] -= eps
        fd = (_chamfer_reference(hi, t) - _chamfer_reference(lo, t))[0] / (2 * eps)
        np.testing.assert_allclose(grad[0, i, c], fd, rtol=1e-3, atol=1e-5)


def test_nearest_indices_equal_brute_force():
    a, b = rng.normal(size=(2, 40, 3)), rng.normal(size=(2, 30, 3))
    want = np.sum((a[:, :, None] - b[:, None]) ** 2, -1).argmin(-1)
    got = losses.nearest_indices(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
    np.testing.assert_array_equal(np.asarray(got), want)
    np.testing.assert_array_equal(np.asarray(losses.nearest_points(jnp.asarray(a), jnp.asarray(b))),
                                  np.take_along_axis(b, want[..., None], 1).astype(np.float32))


def test_nearest_neighbour_losses_keep_no_pairwise_array():
    """vertex_chamfer's gradient and the contact loss's compile without a (B, N, M) array: at
    batch 2 and level-4 icospheres (2562 points each, hand 778) XLA's temporary buffers stay under
    a tenth of one such array (52 MB; the matrix-product form kept 2 of them at any batch)."""
    verts, faces = icosphere(4)
    v, faces = jnp.asarray(verts, jnp.float32), jnp.asarray(faces)
    obj = jnp.stack([v, 0.5 * v])
    hand = obj[:, :778] * 1.1
    pairwise = 2 * 2562 * 2562 * 4
    chamfer = jax.jit(jax.grad(losses.vertex_chamfer)).lower(obj, obj[::-1]).compile()
    assert chamfer.memory_analysis().temp_size_in_bytes < pairwise / 10
    contact = jax.jit(jax.grad(lambda h, o: sum(losses.contact_loss(h, o, faces, jnp.arange(5))),
                               argnums=(0, 1))).lower(hand, obj).compile()
    assert contact.memory_analysis().temp_size_in_bytes < 2 * 778 * 2562 * 4 / 10


def test_contact_loss_reference():
    v, f = icosphere(2)
    obj = jnp.asarray(v[None] * 0.5)  # sphere of radius 0.5
    n = jax.jit(lambda o: losses.vertex_normals(o, f))(obj)
    np.testing.assert_allclose(np.sum(np.asarray(n) * v[None], -1), 1.0, atol=1e-2)  # outward
    # hand: 2 points inside (radius 0.3 and 0.45), 1 outside near (0.55), 1 far (2.0)
    dirs = v[[0, 5, 9, 20]]
    radii = np.array([0.3, 0.45, 0.55, 2.0])
    hand = jnp.asarray((dirs * radii[:, None])[None].astype(np.float32))
    contact = jax.jit(lambda h, o: losses.contact_loss(h, o, f, tip_ids=[1, 2, 3], contact_thresh=0.1))
    att, rep = contact(hand, obj)
    # numpy reference: nearest object vertex distances
    d2 = ((np.asarray(hand)[0][:, None] - np.asarray(obj)[0][None]) ** 2).sum(-1).min(-1)
    np.testing.assert_allclose(rep, (d2[0] + d2[1]) / 4, rtol=1e-5)
    np.testing.assert_allclose(att, (d2[1] + d2[2]) / 3, rtol=1e-5)  # tip 3 is too far
    g = jax.jit(jax.grad(lambda h: sum(contact(h, obj))))(hand)
    assert np.all(np.isfinite(g)) and np.abs(g[0, 0]).sum() > 0
