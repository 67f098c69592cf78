"""PoseNet and VoxelNet: paper-size parameter counts (eval_shape), tiny forward/backward; pooling."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.models.layers import max_pool, max_pool_with_argmax, max_unpool
from sgf_jax.models.posenet import PoseNet, PoseNetConfig
from sgf_jax.models.voxelnet import VoxelNet, VoxelNetConfig


def count(tree):
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))


def test_posenet_paper_size():
    model = PoseNet(PoseNetConfig())
    x = jax.ShapeDtypeStruct((2, 88, 88, 88, 1), jnp.float32)
    v = jax.eval_shape(lambda x: model.init(jax.random.PRNGKey(0), x), x)
    assert abs(count(v["params"]) / 3_410_717 - 1) < 0.005
    hm_hand, hm_obj = jax.eval_shape(model.apply, v, x)
    assert hm_hand.shape == (2, 44, 44, 44, 21) and hm_obj.shape == (2, 44, 44, 44, 8)


def test_voxelnet_paper_size():
    model = VoxelNet(VoxelNetConfig())
    x = jax.ShapeDtypeStruct((2, 44, 44, 44, 30), jnp.float32)
    v = jax.eval_shape(lambda x: model.init(jax.random.PRNGKey(0), x), x)
    assert abs(count(v["params"]) / 2.9e6 - 1) < 0.02
    logits, f_v = jax.eval_shape(model.apply, v, x)
    assert logits.shape == (2, 44, 44, 44, 2) and f_v.shape == (2, 11, 11, 11, 112)


def _tiny_step(model, x):
    @jax.jit
    def run(x):
        v = model.init(jax.random.PRNGKey(0), x)

        def loss(p):
            out, upd = model.apply({"params": p, "batch_stats": v["batch_stats"]}, x, train=True,
                                   mutable=["batch_stats"])
            return sum(jnp.sum(jnp.sin(o)) for o in jax.tree.leaves(out)), (out, upd)

        (_, (out, upd)), grads = jax.value_and_grad(loss, has_aux=True)(v["params"])
        return out, upd, grads, v
    return run(x)


def test_posenet_tiny_forward_backward():
    model = PoseNet(PoseNetConfig(grid=8, width=0.25, conv_impl="xla"))
    x = (jax.random.uniform(jax.random.PRNGKey(1), (2, 8, 8, 8, 1)) > 0.7).astype(jnp.float32)
    (hm_hand, hm_obj), upd, grads, v = _tiny_step(model, x)
    assert hm_hand.shape == (2, 4, 4, 4, 21) and hm_obj.shape == (2, 4, 4, 4, 8)
    assert all(bool(np.isfinite(g).all()) for g in jax.tree.leaves(grads))
    assert float(np.abs(grads["hand_head"]["kernel"]).sum()) > 0
    # train mode updated the running statistics
    moved = [float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in zip(jax.tree.leaves(upd["batch_stats"]),
                                                          jax.tree.leaves(v["batch_stats"]))]
    assert max(moved) > 0


def test_posenet_bfloat16_compute_keeps_float32_params():
    model = PoseNet(PoseNetConfig(grid=8, width=0.25, dtype="bfloat16", conv_impl="xla"))
    x = jnp.ones((1, 8, 8, 8, 1))
    v, (hm_hand, _) = jax.jit(lambda x: (lambda v: (v, model.apply(v, x)))(model.init(jax.random.PRNGKey(0), x)))(x)
    assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(v))
    assert hm_hand.dtype == jnp.float32 and bool(jnp.isfinite(hm_hand).all())
    inner = jax.make_jaxpr(lambda v: model.apply(v, x))(v)
    assert "bf16" in str(inner)  # the convolutions run in bfloat16


def test_voxelnet_tiny_forward_backward():
    model = VoxelNet(VoxelNetConfig(grid=8, width=0.25, conv_impl="xla"))
    x = jax.random.uniform(jax.random.PRNGKey(1), (2, 8, 8, 8, 30))
    (logits, f_v), _, grads, _ = _tiny_step(model, x)
    assert logits.shape == (2, 8, 8, 8, 2) and f_v.shape == (2, 2, 2, 2, model.cfg.fv_channels)
    assert all(bool(np.isfinite(g).all()) for g in jax.tree.leaves(grads))


def test_bad_grid_is_a_clear_error():
    with pytest.raises(ValueError, match="PoseNetConfig.grid"):
        PoseNetConfig(grid=30)
    with pytest.raises(ValueError, match="PoseNet expects"):
        PoseNet(PoseNetConfig(grid=8)).init(jax.random.PRNGKey(0), jnp.zeros((1, 16, 16, 16, 1)))


def test_pooling_and_unpooling_match_numpy():
    x = np.random.default_rng(0).normal(size=(2, 4, 6, 4, 3)).astype(np.float32)
    x[0, 0, 0, 0, 0] = x[0, 1, 1, 1, 0] = 9.0  # a tie: the first in raster order wins
    pooled, arg = max_pool_with_argmax(jnp.asarray(x))
    win = x.reshape(2, 2, 2, 3, 2, 2, 2, 3).transpose(0, 1, 3, 5, 7, 2, 4, 6).reshape(2, 2, 3, 2, 3, 8)
    np.testing.assert_array_equal(pooled, win.max(-1))
    np.testing.assert_array_equal(max_pool(jnp.asarray(x)), win.max(-1))
    np.testing.assert_array_equal(arg, win.argmax(-1))
    up = np.asarray(max_unpool(pooled, arg))
    ref = np.zeros_like(x)
    for idx in np.ndindex(*pooled.shape):
        b, i, j, k, c = idx
        a = int(arg[idx])
        ref[b, 2 * i + a // 4, 2 * j + (a // 2) % 2, 2 * k + a % 2, c] = pooled[idx]
    np.testing.assert_array_equal(up, ref)
