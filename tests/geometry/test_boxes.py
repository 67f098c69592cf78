"""Box corner symmetries: the half-turn relabellings and the error that does not count them."""
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.geometry import boxes
from sgf_jax.geometry.rotations import axis_angle_to_matrix

SIGNS = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))


def _box(rng, extents, shuffle=True):
    """8 corners of a box with `extents`, randomly rotated and placed, in a random order; + R, t."""
    R = np.asarray(axis_angle_to_matrix(rng.normal(size=3)))
    t = rng.uniform(-100, 100, 3)
    corners = (SIGNS * np.asarray(extents) / 2) @ R.T + t
    if shuffle:
        corners = corners[rng.permutation(8)]
    return corners, R, t


@pytest.mark.parametrize("extents", [(80.0, 50.0, 20.0), (60.0, 60.0, 60.0), (70.0, 30.0, 0.0)])
def test_half_turns_map_the_box_onto_itself(extents):
    rng = np.random.default_rng(0)
    corners, R, t = _box(rng, extents)
    perms = boxes.half_turn_permutations(corners)
    assert perms.shape == (4, 8)
    np.testing.assert_array_equal(perms[0], np.arange(8))
    if extents[2] > 0:  # coinciding corners (a flat box) may swap: either is right
        for p in perms:
            assert sorted(p) == list(range(8))
    center = corners.mean(0)
    for k, axis in enumerate(R.T):  # the box's own axes (columns of R), any order
        turn = 2 * np.outer(axis, axis) - np.eye(3)
        turned = (corners - center) @ turn.T + center
        # some row of perms is this turn: corners[perm] is where each corner went
        assert min(np.abs(corners[p] - turned).max() for p in perms[1:]) < 1e-6


def test_symmetric_error_forgives_exactly_the_half_turns():
    rng = np.random.default_rng(1)
    gt, R, t = _box(rng, (90.0, 40.0, 25.0))
    center = gt.mean(0)
    axis = R[:, 1]
    turned = (gt - center) @ (2 * np.outer(axis, axis) - np.eye(3)).T + center
    plain = np.linalg.norm(turned - gt, axis=-1).mean()
    assert plain > 20 and boxes.symmetric_corner_error(gt, turned) < 1e-6
    # a quarter turn is not a symmetry of this box: its error stays
    quarter = np.asarray(axis_angle_to_matrix(axis * np.pi / 2))
    q = (gt - center) @ quarter.T + center
    assert boxes.symmetric_corner_error(gt, q) > 10
    # never above the plain error; equal to it for a small perturbation
    noisy = gt + rng.normal(scale=2.0, size=gt.shape)
    np.testing.assert_allclose(boxes.symmetric_corner_error(gt, noisy),
                               np.linalg.norm(noisy - gt, axis=-1).mean(), rtol=1e-12)
    wild = rng.normal(scale=60.0, size=gt.shape)
    assert boxes.symmetric_corner_error(gt, wild) <= np.linalg.norm(wild - gt, axis=-1).mean() + 1e-9


def test_batched_jnp_under_jit_equals_numpy():
    rng = np.random.default_rng(2)
    gt = np.stack([_box(rng, rng.uniform(10, 100, 3))[0] for _ in range(6)]).reshape(2, 3, 8, 3)
    pred = gt + rng.normal(scale=30.0, size=gt.shape)
    want = boxes.symmetric_corner_error(gt, pred)
    assert want.shape == (2, 3)
    got = jax.jit(boxes.symmetric_corner_error)(jnp.asarray(gt, jnp.float32), jnp.asarray(pred, jnp.float32))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4)
