"""The fused attention kernel (attention_ops, cpu_conv3d.cc) against graformer.attention_core's XLA form."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.geometry.graph import mesh_graph
from sgf_jax.geometry.icosphere import icosphere
from sgf_jax.models import attention_ops, cpu_kernels
from sgf_jax.models.graformer import GraFormer, GraFormerConfig, attention_core
from tests.models.kernels import kernels_or_skip


def _qkvg(shape, seed):
    return [2.0 * jax.random.normal(k, shape) for k in jax.random.split(jax.random.PRNGKey(seed), 4)]


def _value_and_grads(impl, q, k, v, g, dropout=0.0, key=None):
    def loss(q, k, v):
        o = attention_core(q, k, v, dropout=dropout, key=key, impl=impl)
        return jnp.sum(o * g), o
    (_, o), grads = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))(q, k, v)
    return o, grads


@pytest.mark.parametrize("shape, dropout", [
    ((2, 3, 37, 5), 0.0),    # N and c not multiples of the vector width; several row blocks per item
    ((1, 2, 70, 16), 0.25),  # dropout: the same mask as XLA's form for the same key
    ((2, 1, 9, 32), 0.5),    # fewer rows than one register block, two channel vectors
])
def test_kernel_equals_xla_values_and_gradients(shape, dropout):
    kernels_or_skip()
    q, k, v, g = _qkvg(shape, seed=shape[2])
    key = jax.random.PRNGKey(11) if dropout else None
    o_ref, g_ref = _value_and_grads("xla", q, k, v, g, dropout, key)
    o, grads = _value_and_grads("cpu_kernel", q, k, v, g, dropout, key)
    np.testing.assert_allclose(o, o_ref, rtol=1e-5, atol=1e-5 * float(jnp.abs(o_ref).max()))
    for a, b in zip(grads, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * float(jnp.abs(b).max()))
    if dropout:  # the mask really is applied: another key gives other outputs
        other, _ = _value_and_grads("cpu_kernel", q, k, v, g, dropout, jax.random.PRNGKey(12))
        assert float(jnp.abs(other - o).max()) > 0.1 * float(jnp.abs(o).max())


def test_graformer_trains_the_same_on_the_kernel_and_on_xla():
    """A whole GraFormer in training mode (attention dropout on, same rng): the kernel and XLA's
    attention give the same loss and parameter gradients."""
    kernels_or_skip()
    _, faces = icosphere(1)
    graph = mesh_graph(faces, 42)
    cfg = GraFormerConfig(in_features=6, hidden=16, num_layers=1, num_heads=2, attn_dropout=0.3)
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 42, 6))
    models = {impl: GraFormer(dataclasses.replace(cfg, attention_impl=impl), graph) for impl in ("xla", "cpu_kernel")}
    variables = models["xla"].init(jax.random.PRNGKey(0), x)

    def loss(impl):
        return lambda p: jnp.sum(jnp.sin(models[impl].apply(p, x, train=True, rngs={"dropout": jax.random.PRNGKey(3)})))
    (l0, g0), (l1, g1) = (jax.jit(jax.value_and_grad(loss(impl)))(variables) for impl in ("xla", "cpu_kernel"))
    np.testing.assert_allclose(l1, l0, rtol=1e-5)
    scale = max(float(jnp.abs(a).max()) for a in jax.tree.leaves(g0))
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1)):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * scale)
    att = g1["params"]["attention0"]["attention"]["query"]["kernel"]
    assert float(jnp.abs(att).sum()) > 0


def test_auto_runs_the_kernel_only_where_it_may():
    kernels_or_skip()
    q, k, v, _ = _qkvg((1, 2, 20, 8), seed=0)
    hlo = lambda fn, *a: jax.jit(fn).lower(*a).as_text()
    fwd = lambda q, k, v: attention_core(q, k, v)
    grad = jax.grad(lambda q, k, v: jnp.sum(attention_core(q, k, v, dropout=0.1, key=jax.random.PRNGKey(0))))
    assert cpu_kernels.ATTENTION_TARGET in hlo(fwd, q, k, v)
    assert cpu_kernels.ATTENTION_BWD_TARGET in hlo(grad, q, k, v)
    assert "sgf_attention" not in hlo(lambda q, k, v: attention_core(q, k, v, impl="xla"), q, k, v)
    with cpu_kernels.portable():  # exports: XLA's form, for 'cpu_kernel' too (new functions: jit's cache)
        assert "sgf_attention" not in hlo(lambda q, k, v: attention_core(q, k, v), q, k, v)
        assert "sgf_attention" not in hlo(lambda q, k, v: attention_core(q, k, v, impl="cpu_kernel"), q, k, v)
    qb, kb, vb = (t.astype(jnp.bfloat16) for t in (q, k, v))
    out = attention_core(qb, kb, vb)  # bfloat16: XLA's form
    assert out.dtype == jnp.bfloat16 and "sgf_attention" not in hlo(lambda q, k, v: attention_core(q, k, v), qb, kb, vb)
    with pytest.raises(ValueError, match="'cpu_kernel' needs float32"):
        attention_core(qb, kb, vb, impl="cpu_kernel")
    big = jax.ShapeDtypeStruct((8, 4, 12000, 8), jnp.float32)  # B h N^2 > 2^32: no dropout counter
    assert attention_ops.form("auto", big, 6554) == "xla" and attention_ops.form("auto", big, 0) == "cpu_kernel"


def test_bad_attention_settings_are_refused():
    q = jnp.ones((1, 2, 5, 4))
    with pytest.raises(ValueError, match="attention_impl must be one of"):
        GraFormerConfig(attention_impl="flash")
    with pytest.raises(ValueError, match="impl must be one of"):
        attention_core(q, q, q, impl="flash")
    with pytest.raises(ValueError, match="one shape"):
        attention_ops.attention(q, q, q[:, :, :4], scale=0.5)
    with pytest.raises(ValueError, match="threshold"):
        attention_ops.attention(q, q, q, scale=0.5, threshold=70000)
