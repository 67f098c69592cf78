"""Linear blend skinning (hands.base.lbs) against a homogeneous-transform chain, joint by joint."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sgf_jax.geometry.rotations import axis_angle_to_matrix
from sgf_jax.hands.base import _lbs_levels, lbs, tree_levels
from sgf_jax.hands.joints import MANO_PARENTS
from tests.hands.reference import chain_skinning

# A tree whose numbering interleaves depths (joint 3 is a child of the root, 4 a grandchild...):
# the level order differs from the joint order.
ODD_TREE = [-1, 0, 1, 0, 3, 2, 0, 4, 6, 5]


def reference_lbs(v_shaped, joints_rest, pose, weights, parents):
    """The 4x4 chain (tests/hands/reference.py) with scipy's rotations. One example."""
    return chain_skinning(v_shaped, joints_rest, Rotation.from_rotvec(pose).as_matrix(), weights,
                          parents)


def _problem(rng, parents, V=60, batch=()):
    J = len(parents)
    joints_rest = rng.normal(0.0, 30.0, batch + (J, 3))
    v_shaped = rng.normal(0.0, 40.0, batch + (V, 3))
    weights = rng.random((V, J)) ** 4
    weights /= weights.sum(axis=1, keepdims=True)
    pose = rng.normal(0.0, 0.8, batch + (J, 3))
    pose[..., 2, :] = 0.0  # the zero rotation (Rodrigues' small-angle branch)
    return v_shaped, joints_rest, pose, weights


def _array_form(v_shaped, joints_rest, pose, weights, parents):
    return _lbs_levels(np, v_shaped, joints_rest, pose, weights, *tree_levels(tuple(parents)))


@pytest.mark.parametrize("form", [lbs, _array_form], ids=["compiled", "array_form"])
@pytest.mark.parametrize("parents", [list(MANO_PARENTS), ODD_TREE], ids=["mano", "odd"])
def test_lbs_equals_the_transform_chain(parents, form):
    """numpy: the compiled loop (lbs) and the array form jnp runs, in float64."""
    rng = np.random.default_rng(0)
    v_shaped, joints_rest, pose, weights = _problem(rng, parents, batch=(3,))
    verts, joints = form(v_shaped, joints_rest, pose, weights, parents)
    assert verts.dtype == joints.dtype == np.float64
    assert verts.shape == v_shaped.shape and joints.shape == joints_rest.shape
    for b in range(3):
        rv, rj = reference_lbs(v_shaped[b], joints_rest[b], pose[b], weights, parents)
        np.testing.assert_allclose(verts[b], rv, rtol=0, atol=1e-9)
        np.testing.assert_allclose(joints[b], rj, rtol=0, atol=1e-9)


def test_lbs_broadcasts_batch_axes_and_keeps_float32():
    rng = np.random.default_rng(3)
    v_shaped, joints_rest, pose, weights = _problem(rng, ODD_TREE, batch=(2, 1))
    pose = np.broadcast_to(pose[:1], (1, 4) + pose.shape[2:]).copy()
    pose[0, :, 1] += rng.normal(0.0, 0.5, (4, 3))
    verts, joints = lbs(v_shaped, joints_rest, pose, weights, np.asarray(ODD_TREE))
    assert verts.shape == (2, 4, 60, 3) and joints.shape == (2, 4, len(ODD_TREE), 3)
    rv, rj = reference_lbs(v_shaped[1, 0], joints_rest[1, 0], pose[0, 3], weights, ODD_TREE)
    np.testing.assert_allclose(verts[1, 3], rv, atol=1e-9)
    np.testing.assert_allclose(joints[1, 3], rj, atol=1e-9)
    f32 = [a.astype(np.float32) for a in (v_shaped, joints_rest, pose)]
    v32, j32 = lbs(*f32, weights, ODD_TREE)
    assert v32.dtype == j32.dtype == np.float32
    np.testing.assert_allclose(v32, verts, atol=2e-3)


def test_lbs_jnp_equals_numpy_and_has_gradients():
    rng = np.random.default_rng(1)
    v_shaped, joints_rest, pose, weights = _problem(rng, ODD_TREE, batch=(2,))
    v_np, j_np = lbs(v_shaped, joints_rest, pose, weights, ODD_TREE)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    fn = jax.jit(lambda v, j, p: lbs(v, j, p, weights, ODD_TREE))
    v_j, j_j = fn(f32(v_shaped), f32(joints_rest), f32(pose))
    np.testing.assert_allclose(np.asarray(v_j), v_np, atol=2e-3)
    np.testing.assert_allclose(np.asarray(j_j), j_np, atol=2e-3)
    grad = jax.jit(jax.grad(lambda p: fn(f32(v_shaped), f32(joints_rest), p)[0].sum()))(
        jnp.zeros_like(f32(pose)))
    assert np.isfinite(np.asarray(grad)).all() and np.abs(np.asarray(grad)).max() > 0


def test_axis_angle_to_matrix_is_rodrigues():
    rng = np.random.default_rng(2)
    aa = np.concatenate([rng.normal(0.0, 1.5, (20, 3)), np.zeros((1, 3)), [[1e-7, 0, 0]]])
    R = axis_angle_to_matrix(aa)
    np.testing.assert_allclose(R, Rotation.from_rotvec(aa).as_matrix(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)


def test_tree_levels_orders_by_depth_and_rejects_bad_trees():
    levels, inverse = tree_levels(tuple(ODD_TREE))
    assert [list(j) for j, _, _ in levels] == [[1, 3, 6], [2, 4, 8], [5, 7], [9]]
    order = [0] + [int(k) for j, _, _ in levels for k in j]
    assert [order[i] for i in inverse] == list(range(len(ODD_TREE)))
    with pytest.raises(ValueError, match="parents\\[0\\] must be -1"):
        tree_levels((0, 0))
    with pytest.raises(ValueError, match="joint 1's parent 2 does not precede it"):
        tree_levels((-1, 2, 0))
