"""The fused attention kernel (attention_ops, cpu_conv3d.cc) against graformer.attention_core's XLA form."""
import jax
import jax.numpy as jnp
import pytest

from sgf_jax.models import attention_ops, cpu_kernels
from sgf_jax.models.graformer import GraFormerConfig, attention_core
from tests.models.kernels import assert_attention_equals_xla, assert_graformer_trains_alike, kernels_or_skip, qkvg


@pytest.mark.parametrize("shape, dropout", [
    ((2, 3, 37, 5), 0.0),    # N and c not multiples of the vector width; several row blocks per item
    ((1, 2, 70, 16), 0.25),  # dropout: the same mask as XLA's form for the same key
    ((2, 1, 9, 32), 0.5),    # fewer rows than one register block, two channel vectors
])
def test_kernel_equals_xla_values_and_gradients(shape, dropout):
    kernels_or_skip()
    assert_attention_equals_xla("cpu_kernel", shape, dropout)


def test_graformer_trains_the_same_on_the_kernel_and_on_xla():
    kernels_or_skip()
    assert_graformer_trains_alike("cpu_kernel")


def test_auto_runs_the_kernel_only_where_it_may():
    kernels_or_skip()
    q, k, v, _ = qkvg((1, 2, 20, 8), seed=0)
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
