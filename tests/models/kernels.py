"""What the model tests of the kernels share: the skip where they need the C++ CPU kernels in
use, and the checks of an attention form against XLA's."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.models import cpu_kernels


def kernels_or_skip():
    """Skips the calling test unless the C++ kernels run here (float32 on one CPU device, built);
    returns the cpu_kernels module."""
    if not cpu_kernels.usable(jnp.float32):
        pytest.skip("the C++ CPU kernels are not in use here (no compiler, GPU, or several devices)")
    return cpu_kernels


def assert_graformer_trains_alike(impl, hidden=16):
    """A whole GraFormer in training mode (attention dropout on, same rng): attention_impl `impl`
    and XLA's form give the same loss and parameter gradients, the attention's own nonzero."""
    import dataclasses

    from sgf_jax.geometry.graph import mesh_graph
    from sgf_jax.geometry.icosphere import icosphere
    from sgf_jax.models.graformer import GraFormer, GraFormerConfig

    _, faces = icosphere(1)
    graph = mesh_graph(faces, 42)
    cfg = GraFormerConfig(in_features=6, hidden=hidden, num_layers=1, num_heads=2, attn_dropout=0.3)
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 42, 6))
    models = {i: GraFormer(dataclasses.replace(cfg, attention_impl=i), graph) for i in ("xla", impl)}
    variables = models["xla"].init(jax.random.PRNGKey(0), x)

    def loss(i):
        return lambda p: jnp.sum(jnp.sin(models[i].apply(p, x, train=True, rngs={"dropout": jax.random.PRNGKey(3)})))
    (l0, g0), (l1, g1) = (jax.jit(jax.value_and_grad(loss(i)))(variables) for i in ("xla", impl))
    np.testing.assert_allclose(l1, l0, rtol=1e-5)
    scale = max(float(np.abs(a).max()) for a in jax.tree.leaves(g0))
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1)):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * scale)
    att = g1["params"]["attention0"]["attention"]["query"]["kernel"]
    assert float(jnp.abs(att).sum()) > 0


def qkvg(shape, seed, dtype=jnp.float32):
    """Random q, k, v and an output cotangent g of `shape`."""
    return [(2.0 * jax.random.normal(k, shape)).astype(dtype)
            for k in jax.random.split(jax.random.PRNGKey(seed), 4)]


def attention_value_and_grads(impl, q, k, v, g, dropout=0.0, key=None):
    """attention_core's output and its q / k / v gradients of sum(out * g), jitted."""
    from sgf_jax.models.graformer import attention_core

    def loss(q, k, v):
        o = attention_core(q, k, v, dropout=dropout, key=key, impl=impl)
        return jnp.sum(o.astype(jnp.float32) * g.astype(jnp.float32)), o
    (_, o), grads = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))(q, k, v)
    return o, grads


def assert_attention_equals_xla(impl, shape, dropout):
    """Attention form `impl` gives XLA's values and gradients to float32 rounding, with the same
    dropout mask for the same key (and another key's mask really differs)."""
    q, k, v, g = qkvg(shape, seed=shape[2])
    key = jax.random.PRNGKey(11) if dropout else None
    o_ref, g_ref = attention_value_and_grads("xla", q, k, v, g, dropout, key)
    o, grads = attention_value_and_grads(impl, q, k, v, g, dropout, key)
    np.testing.assert_allclose(o, o_ref, rtol=1e-5, atol=1e-5 * float(jnp.abs(o_ref).max()))
    for a, b in zip(grads, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * float(jnp.abs(b).max()))
    if dropout:
        other, _ = attention_value_and_grads(impl, q, k, v, g, dropout, jax.random.PRNGKey(12))
        assert float(jnp.abs(other - o).max()) > 0.1 * float(jnp.abs(o).max())
