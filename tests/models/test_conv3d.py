"""Every conv3d lowering computes the same function and the same gradients as XLA's native 3D conv.

Tolerance: float32, unit-normal inputs; outputs and gradients agree to 2e-5 of the reference's
largest magnitude (observed ~2e-6: only summation order differs).
"""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.models import conv3d as c3

RTOL = 2e-5
FAST = [i for i in c3.IMPLS if i not in ("auto", "xla")]


def _close(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=0, atol=RTOL * max(np.abs(b).max(), 1e-6))


def _randn(seed, shape):
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape), jnp.float32)


def _grads(fn, x, w):
    """Output and (d/dx, d/dw) of a fixed random linear functional of fn(x, w)."""
    y = fn(x, w)
    probe = _randn(7, y.shape)
    gx, gw = jax.grad(lambda x, w: jnp.sum(fn(x, w) * probe), argnums=(0, 1))(x, w)
    return y, gx, gw


# (kernel, strides, Cin, Cout, spatial shape): PoseNet k7 / k3 / k1, VoxelNet k1 / k3 / k5, strides.
CASES = [
    (7, 1, 1, 4, (9, 8, 10)),
    (3, 1, 3, 5, (6, 7, 5)),
    (1, 1, 3, 5, (4, 5, 6)),
    (5, 1, 2, 3, (7, 6, 5)),
    (3, 2, 2, 3, (8, 7, 6)),
    (1, 2, 3, 2, (5, 6, 4)),
]


@pytest.mark.parametrize("impl", FAST)
@pytest.mark.parametrize("k,s,cin,cout,shape", CASES)
def test_conv3d_matches_xla(impl, k, s, cin, cout, shape):
    x = _randn(k * 10 + s, (2,) + shape + (cin,))
    w = _randn(k * 10 + s + 1, (k, k, k, cin, cout))

    @jax.jit
    def both(x, w):
        return [_grads(lambda a, b: c3.conv3d(a, b, s, "SAME", i), x, w) for i in ("xla", impl)]

    ref, got = both(x, w)
    for g, r in zip(got, ref):
        _close(g, r)


@pytest.mark.parametrize("impl", FAST)
def test_conv3d_valid_and_explicit_padding(impl):
    x, w = _randn(0, (1, 6, 5, 7, 2)), _randn(1, (3, 3, 3, 2, 3))
    pads = ("VALID", 2, ((0, 1), (2, 0), (1, 1)))
    out = jax.jit(lambda x, w: [[c3.conv3d(x, w, 1, p, i) for i in (impl, "xla")] for p in pads])(x, w)
    for got, ref in out:
        _close(got, ref)


@pytest.mark.parametrize("impl", FAST)
def test_conv_transpose3d_matches_xla(impl):
    x, w = _randn(0, (2, 3, 4, 2, 3)), _randn(1, (2, 2, 2, 3, 4))
    ref, got = jax.jit(lambda x, w: [
        _grads(lambda a, b: c3.conv_transpose3d(a, b, 2, i), x, w) for i in ("xla", impl)])(x, w)
    assert got[0].shape == (2, 6, 8, 4, 4)
    for g, r in zip(got, ref):
        _close(g, r)


@pytest.mark.parametrize("impl", c3.IMPLS)
def test_modules_match_flax_conv(impl):
    """Same parameter tree and outputs as nn.Conv / nn.ConvTranspose, so params are interchangeable."""
    x = _randn(0, (1, 4, 4, 4, 3))
    pairs = [(nn.Conv(5, (3, 3, 3)), c3.Conv3D(5, 3, impl=impl)),
             (nn.ConvTranspose(5, (2, 2, 2), (2, 2, 2), padding="VALID"), c3.ConvTranspose3D(5, impl=impl))]
    for ref, mod in pairs:
        shapes = jax.eval_shape(ref.init, jax.random.PRNGKey(0), x)
        assert jax.eval_shape(mod.init, jax.random.PRNGKey(0), x) == shapes
        v = jax.tree.map(lambda s: _randn(s.size, s.shape), shapes)  # non-zero bias too
        got, want = jax.jit(lambda v, x: (mod.apply(v, x), ref.apply(v, x)))(v, x)
        _close(got, want)


def test_bfloat16_gradients():
    """Every path (incl. the FFT kernel gradient of large few-channel kernels) runs in bfloat16."""
    x = _randn(0, (1, 6, 6, 6, 1)).astype(jnp.bfloat16)
    w = _randn(1, (5, 5, 5, 1, 2)).astype(jnp.bfloat16)
    loss = lambda i: lambda x, w: jnp.sum(c3.conv3d(x, w, 1, "SAME", i).astype(jnp.float32) ** 2)
    got, ref = jax.jit(lambda x, w: [jax.grad(loss(i), argnums=(0, 1))(x, w) for i in ("stacked2d", "xla")])(x, w)
    for g, r in zip(got, ref):
        assert g.dtype == jnp.bfloat16
        np.testing.assert_allclose(np.float32(g), np.float32(r), atol=0.02 * float(jnp.abs(r.astype(jnp.float32)).max()))


def test_module_dtype_and_no_bias():
    x = jnp.ones((1, 4, 4, 4, 2))
    mod = c3.Conv3D(3, 3, use_bias=False, dtype=jnp.bfloat16)
    v = jax.eval_shape(mod.init, jax.random.PRNGKey(0), x)
    assert set(v["params"]) == {"kernel"} and v["params"]["kernel"].dtype == jnp.float32
    assert jax.eval_shape(mod.apply, v, x).dtype == jnp.bfloat16


def test_auto_is_chosen_per_platform_at_lowering():
    """'auto' lowers to the CPU form alone on CPU (no runtime branch), and an export for CPU and
    CUDA carries both forms, picked by the platform it is compiled for."""
    assert c3.resolve_impl("auto", "cpu") == c3.CPU_IMPL and c3.resolve_impl("auto", "cuda") == "xla"
    x, w = jnp.ones((1, 4, 4, 4, 2)), jnp.ones((3, 3, 3, 2, 3))
    f = lambda i: jax.jit(lambda x, w: c3.conv3d(x, w, 1, "SAME", i))
    hlo = lambda i: f(i).lower(x, w).compile().as_text()
    assert "conditional" not in hlo("auto")
    assert "b01f_01io->b01f" in hlo("auto")  # the 2D convolution of the stacked form
    exp = jax.export.export(f("auto"), platforms=("cpu", "cuda"))(x, w)
    assert exp.platforms == ("cpu", "cuda")
    assert "stablehlo.case" in exp.mlir_module()  # resolved when compiled for one platform
    _close(exp.call(x, w), c3.conv3d(x, w, 1, "SAME", "xla"))


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="impl"):
        c3.resolve_impl("cudnn")
    with pytest.raises(ValueError, match="channels"):
        c3.conv3d(jnp.ones((1, 4, 4, 4, 2)), jnp.ones((3, 3, 3, 3, 1)))
    with pytest.raises(ValueError, match=r"\(B,X,Y,Z,C\)"):
        c3.conv3d(jnp.ones((4, 4, 4, 2)), jnp.ones((3, 3, 3, 2, 1)))
    with pytest.raises(ValueError, match="kernel_size == strides"):
        c3.conv_transpose3d(jnp.ones((1, 2, 2, 2, 1)), jnp.ones((3, 3, 3, 1, 1)), 2)
