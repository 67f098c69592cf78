"""The procedural hand: topology, size (SPEC 9), regressor, numpy == jnp skinning, joint limits."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from sgf_jax.hands import HandModel, get_hand_model
from sgf_jax.hands.joints import MANO16_CANONICAL_SLOT
from sgf_jax.hands.procedural import (FINGERS, JOINT_LIMITS, clamp_pose, local_to_pose,
                                      pose_to_local, within_limits)


@pytest.fixture(scope="module")
def hand():
    return get_hand_model("procedural")


def random_poses(rng, n, scale=1.0):
    """Poses inside the joint limits, random root rotation."""
    lo, hi = JOINT_LIMITS[1:, :, 0], JOINT_LIMITS[1:, :, 1]
    local = np.zeros((n, 16, 3))
    local[:, 1:] = lo + (hi - lo) * rng.random((n, 15, 3)) * scale
    pose = np.asarray(local_to_pose(local))
    pose[:, :3] = rng.normal(0.0, 1.0, (n, 3))
    return pose


def test_interface_and_counts(hand):
    assert isinstance(hand, HandModel)
    assert hand.num_verts == 780 and abs(hand.num_verts - 778) <= 5
    assert hand.faces.shape == (1536, 3) and hand.faces.max() < hand.num_verts
    assert hand.template_verts.shape == (780, 3) and hand.joint_regressor.shape == (16, 780)
    verts, joints = hand(np.zeros(48), np.zeros(3), np.zeros(3))
    assert verts.shape == (780, 3) and joints.shape == (21, 3)
    np.testing.assert_allclose(verts, hand.template_verts, atol=1e-4)


def test_each_part_is_closed_and_watertight(hand):
    mesh = trimesh.Trimesh(hand.template_verts, hand.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    for part in range(len(FINGERS) + 1):
        ids = np.flatnonzero(hand.vertex_part == part)
        faces = hand.faces[np.isin(hand.faces, ids).all(1)]
        sub = trimesh.Trimesh(hand.template_verts, faces, process=False)
        assert sub.is_watertight and sub.volume > 0, part


def test_rest_size_matches_spec(hand):
    _, joints = hand(np.zeros(48), np.zeros(3), np.zeros(3))
    assert 185.0 <= np.linalg.norm(joints[12] - joints[0]) <= 190.0  # wrist -> middle tip
    palm = hand.template_verts[hand.vertex_part == 0]
    assert 80.0 <= np.ptp(palm[:, 0]) <= 85.0  # palm width
    bone = np.linalg.norm(joints[6] - joints[5])  # index MCP -> PIP
    assert abs(bone - 40.0) < 1e-3


def test_regressor_equals_kinematic_joints(hand):
    rng = np.random.default_rng(0)
    pose = random_poses(rng, 8)
    shape = rng.normal(0.0, 1.0, (8, 3))
    trans = rng.normal(0.0, 100.0, (8, 3))
    verts, joints = hand(pose, shape, trans)
    regressed = np.einsum("jv,bvi->bji", hand.joint_regressor, verts)  # MANO order
    np.testing.assert_allclose(regressed, joints[:, MANO16_CANONICAL_SLOT], atol=1e-3)
    np.testing.assert_allclose(verts[:, hand.tip_vertex_ids], joints[:, [4, 8, 12, 16, 20]])


def test_lbs_numpy_equals_jnp(hand):
    rng = np.random.default_rng(1)
    pose, shape = random_poses(rng, 3), rng.normal(0.0, 1.0, (3, 3))
    trans = rng.normal(0.0, 50.0, (3, 3))
    v_np, j_np = hand(pose, shape, trans)
    fn = jax.jit(lambda p, s, t: hand(p, s, t))
    v_j, j_j = fn(jnp.asarray(pose, jnp.float32), jnp.asarray(shape, jnp.float32),
                  jnp.asarray(trans, jnp.float32))
    np.testing.assert_allclose(np.asarray(v_j), v_np, atol=2e-3)  # mm, float32 vs float64
    np.testing.assert_allclose(np.asarray(j_j), j_np, atol=2e-3)


def test_jnp_gradient_is_finite_at_the_rest_pose(hand):
    loss = lambda p: hand(p, jnp.zeros(3), jnp.zeros(3))[0][:, 1].sum()  # noqa: E731
    grad = jax.jit(jax.grad(loss))(jnp.zeros(48))
    assert np.isfinite(np.asarray(grad)).all() and np.abs(np.asarray(grad)).max() > 0


def test_joint_limits(hand):
    rng = np.random.default_rng(2)
    wild = rng.normal(0.0, 2.0, (50, 48))
    clamped = clamp_pose(wild)
    assert within_limits(clamped).all() and not within_limits(wild).all()
    np.testing.assert_allclose(clamp_pose(clamped), clamped, atol=1e-12)
    np.testing.assert_allclose(clamped[:, :3], wild[:, :3])  # the root is free
    inside = random_poses(rng, 5)
    np.testing.assert_allclose(clamp_pose(inside), inside, atol=1e-12)
    np.testing.assert_allclose(local_to_pose(pose_to_local(wild)), wild, atol=1e-12)


def test_flexion_curls_towards_the_palm(hand):
    local = np.zeros((16, 3))
    local[[4, 5, 6], 0] = np.pi / 2 * np.array([1.0, 1.0, 0.5])  # middle finger
    _, joints = hand(np.asarray(local_to_pose(local)), np.zeros(3), np.zeros(3))
    assert joints[12, 2] > 30.0  # tip moved to the palm side (+z)


def test_shape_scales_the_hand(hand):
    _, j0 = hand(np.zeros(48), np.zeros(3), np.zeros(3))
    _, j1 = hand(np.zeros(48), np.array([1.0, 0.0, 0.0]), np.zeros(3))
    np.testing.assert_allclose(j1, j0 * 1.05, atol=1e-4)
    v_thick, _ = hand(np.zeros(48), np.array([0.0, 0.0, 1.0]), np.zeros(3))
    assert np.ptp(v_thick[:, 2]) > np.ptp(hand.template_verts[:, 2])


def test_registry_errors():
    with pytest.raises(ValueError, match="not registered"):
        get_hand_model("no_such_hand")
    with pytest.raises(ValueError, match="pose expected"):
        get_hand_model("procedural")(np.zeros(45), np.zeros(3), np.zeros(3))


def test_leading_dimensions_broadcast(hand):
    rng = np.random.default_rng(3)
    pose = random_poses(rng, 4)
    verts, joints = hand(pose[0], rng.normal(size=(2, 3)), np.zeros(3))
    assert verts.shape == (2, 780, 3) and joints.shape == (2, 21, 3)
    verts, _ = hand(pose, np.zeros(3), np.zeros((4, 3)))
    np.testing.assert_allclose(verts[1], hand(pose[1], np.zeros(3), np.zeros(3))[0], atol=1e-9)
