"""models.norm: channel sums, the bias add and BatchNorm equal flax's in values and gradients."""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.models import norm
from tests.models.kernels import kernels_or_skip


@pytest.mark.parametrize("shape", [(2, 4, 4, 4, 8), (3, 5, 3, 7, 6), (1, 2, 2, 2, 300), (4, 16)])
def test_channel_sum_is_the_sum_over_every_axis_but_the_last(shape):
    x = np.random.default_rng(0).standard_normal(shape).astype(np.float32)
    got = jax.jit(norm.channel_sum)(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(got), x.reshape(-1, shape[-1]).sum(0, dtype=np.float64),
                               rtol=1e-5, atol=1e-5)
    assert got.dtype == jnp.float32
    bf = norm.channel_sum(jnp.asarray(x, jnp.bfloat16))  # accumulated in float32
    assert bf.dtype == jnp.float32


def test_channel_sum_traced_for_a_gpu_is_one_plain_reduction():
    """Traced for a GPU the sum is one reduction over the leading axes, with no reshape: the CPU
    form's (rows, R * C) reshape pins the array to a channel-last layout, while XLA runs 3D
    convolutions channel-first on Hopper, so it cost a transpose around every cuDNN convolution
    (benchmarks/gpu_roofline.py --compile). Same values as the CPU form."""
    from sgf_jax.models import cpu_kernels
    x = jnp.asarray(np.random.default_rng(0).standard_normal((2, 4, 6, 4, 8)), jnp.float32)
    with cpu_kernels.tracing_for("gpu"):
        jaxpr = str(jax.make_jaxpr(norm.channel_sum)(x))
        gpu = jax.jit(lambda v: norm.channel_sum(v))(x)  # a jit of its own: tracing_for is not in the cache key
    assert "reshape" not in jaxpr and jaxpr.count("reduce_sum") == 1
    with cpu_kernels.tracing_for("cpu"):  # bfloat16: XLA's form (the C++ kernels are float32 only)
        assert "reshape" in str(jax.make_jaxpr(norm.channel_sum)(jnp.asarray(x, jnp.bfloat16)))
    np.testing.assert_allclose(np.asarray(gpu), np.asarray(jax.jit(norm.channel_sum)(x)), rtol=1e-5, atol=1e-5)


def test_add_bias_gradient():
    rng = np.random.default_rng(1)
    y, b, p = (jnp.asarray(rng.standard_normal(s), jnp.float32) for s in ((2, 3, 4, 5, 6), (6,), (2, 3, 4, 5, 6)))
    ours = jax.grad(lambda y, b: jnp.sum(jnp.sin(norm.add_bias(y, b)) * p), (0, 1))(y, b)
    ref = jax.grad(lambda y, b: jnp.sum(jnp.sin(y + b) * p), (0, 1))(y, b)
    for a, r in zip(ours, ref):
        np.testing.assert_allclose(np.asarray(a), np.asarray(r), rtol=1e-5, atol=1e-5)


def _both(dtype, momentum=0.9):
    kw = dict(momentum=momentum, epsilon=1e-5, dtype=dtype)
    return (lambda train: norm.BatchNorm(use_running_average=not train, **kw),
            lambda train: nn.BatchNorm(use_running_average=not train, **kw))


@pytest.mark.parametrize("dtype, tol", [(jnp.float32, 2e-5), (jnp.bfloat16, 2e-2)])
def test_batch_norm_equals_flax(dtype, tol):
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.standard_normal((3, 4, 5, 6, 8)) * 3 + 1, dtype)
    probe = jnp.asarray(rng.standard_normal(x.shape), jnp.float32)
    ours, flax_bn = _both(dtype)
    v_ours = ours(True).init(jax.random.PRNGKey(0), x)
    v_ref = flax_bn(True).init(jax.random.PRNGKey(0), x)
    assert jax.tree.map(jnp.shape, v_ours) == jax.tree.map(jnp.shape, v_ref)  # same checkpoints
    params = {"scale": jnp.linspace(0.5, 2.0, 8), "bias": jnp.linspace(-1.0, 1.0, 8)}
    stats = {"mean": jnp.linspace(-0.2, 0.2, 8), "var": jnp.linspace(0.5, 1.5, 8)}

    def loss(make, params, x):
        y, upd = make(True).apply({"params": params, "batch_stats": stats}, x, mutable=["batch_stats"])
        return jnp.sum(jnp.tanh(y.astype(jnp.float32)) * probe), (y, upd)

    (l1, (y1, u1)), g1 = jax.jit(jax.value_and_grad(lambda p, x: loss(ours, p, x), (0, 1), has_aux=True))(params, x)
    (l2, (y2, u2)), g2 = jax.jit(jax.value_and_grad(lambda p, x: loss(flax_bn, p, x), (0, 1), has_aux=True))(params, x)
    assert y1.dtype == y2.dtype == dtype
    np.testing.assert_allclose(np.asarray(y1, np.float32), np.asarray(y2, np.float32), rtol=tol, atol=tol)
    for k in ("mean", "var"):
        np.testing.assert_allclose(np.asarray(u1["batch_stats"][k]), np.asarray(u2["batch_stats"][k]),
                                   rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2)):
        scale = float(jnp.max(jnp.abs(b.astype(jnp.float32))))
        np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b, np.float32),
                                   atol=tol * max(scale, 1.0), rtol=0)
    # eval mode: the running statistics
    e1 = ours(False).apply({"params": params, "batch_stats": stats}, x)
    e2 = flax_bn(False).apply({"params": params, "batch_stats": stats}, x)
    np.testing.assert_allclose(np.asarray(e1, np.float32), np.asarray(e2, np.float32), rtol=tol, atol=tol)


def test_gradients_through_the_batch_statistics():
    """The custom backward also carries cotangents of the mean / variance outputs."""
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.standard_normal((2, 3, 3, 3, 5)), jnp.float32)
    scale, bias = jnp.linspace(0.5, 1.5, 5), jnp.linspace(-0.5, 0.5, 5)
    p, q, r = (jnp.asarray(rng.standard_normal(s), jnp.float32) for s in (x.shape, (5,), (5,)))

    def reference(x, scale, bias):
        mean = x.mean((0, 1, 2, 3))
        var = jnp.maximum((x * x).mean((0, 1, 2, 3)) - mean ** 2, 0.0)
        return (x - mean) * (jax.lax.rsqrt(var + 1e-5) * scale) + bias, mean, var

    def loss(fn, *args):
        y, mean, var = fn(*args)
        return jnp.sum(y * p) + jnp.sum(mean * q) + jnp.sum(var * r)

    ours = jax.grad(lambda *a: loss(lambda *b: norm.batch_norm_train(*b, 1e-5, jnp.dtype(jnp.float32)), *a),
                    (0, 1, 2))(x, scale, bias)
    ref = jax.grad(lambda *a: loss(reference, *a), (0, 1, 2))(x, scale, bias)
    for a, b in zip(ours, ref):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_statistics_kernels_equal_xla_and_are_in_the_program():
    """On CPU the batch statistics and the backward's sums are C++ kernels; inside portable() the
    same function is pure XLA. Values, running statistics and gradients agree, with a conv bias as
    BatchNorm's shift and a channel count that is not a SIMD multiple."""
    from sgf_jax.models import conv3d
    ck = kernels_or_skip()
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.standard_normal((2, 5, 4, 6, 19)) * 2 + 3, jnp.float32)
    shift = jnp.asarray(rng.standard_normal(19), jnp.float32)
    probe = jnp.asarray(rng.standard_normal(x.shape), jnp.float32)
    params = {"scale": jnp.linspace(0.5, 2.0, 19), "bias": jnp.linspace(-1.0, 1.0, 19)}
    stats = {"mean": jnp.zeros(19), "var": jnp.ones(19)}
    bn = norm.BatchNorm(use_running_average=False, momentum=0.9)

    def loss(params, x, shift):
        y, upd = bn.apply({"params": params, "batch_stats": stats}, x, shift, mutable=["batch_stats"])
        return jnp.sum(jnp.tanh(y) * probe), upd

    f = jax.jit(jax.value_and_grad(loss, (0, 1, 2), has_aux=True))
    text = f.lower(params, x, shift).compile().as_text()
    assert ck.MOMENTS_TARGET in text and ck.DOTS_TARGET in text
    fast = f(params, x, shift)
    with conv3d.portable():
        g = jax.jit(jax.value_and_grad(loss, (0, 1, 2), has_aux=True))
        assert ck.MOMENTS_TARGET not in g.lower(params, x, shift).compile().as_text()
        slow = g(params, x, shift)
    for a, b in zip(jax.tree.leaves(fast), jax.tree.leaves(slow)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_shift_is_a_bias_added_before_the_batch_norm():
    """BatchNorm(x, shift=b) == BatchNorm(x + b): outputs, running statistics (eval mode too) and
    gradients; b's gradient is the sum of x + b's, which is 0 up to round-off for the output."""
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.standard_normal((2, 4, 3, 5, 8)), jnp.float32)
    b = jnp.asarray(rng.standard_normal(8) * 3, jnp.float32)
    probe = jnp.asarray(rng.standard_normal(x.shape), jnp.float32)
    params = {"scale": jnp.linspace(0.5, 2.0, 8), "bias": jnp.linspace(-1.0, 1.0, 8)}
    stats = {"mean": jnp.linspace(-0.2, 0.2, 8), "var": jnp.linspace(0.5, 1.5, 8)}

    def loss(train, params, x, b, shifted):
        bn = norm.BatchNorm(use_running_average=not train, momentum=0.9)
        v = {"params": params, "batch_stats": stats}
        y, upd = (bn.apply(v, x, b, mutable=["batch_stats"]) if shifted
                  else bn.apply(v, x + b, mutable=["batch_stats"]))
        return jnp.sum(jnp.sin(y) * probe), upd

    for train in (True, False):
        (l1, u1), g1 = jax.value_and_grad(lambda *a: loss(train, *a, True), (0, 1, 2), has_aux=True)(params, x, b)
        (l2, u2), g2 = jax.value_and_grad(lambda *a: loss(train, *a, False), (0, 1, 2), has_aux=True)(params, x, b)
        np.testing.assert_allclose(float(l1), float(l2), rtol=1e-5)
        for a, c in zip(jax.tree.leaves((u1, g1)), jax.tree.leaves((u2, g2))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="shift must be"):
        norm.BatchNorm(use_running_average=False).init(jax.random.PRNGKey(0), x, jnp.zeros(3))


def test_kernel_statistics_are_centred_and_sums_differentiable():
    """A large mean: the kernel's variance is centred (no E[x^2] - E[x]^2 cancellation in float32);
    channel_sum by the kernel has the gradient of a sum."""
    kernels_or_skip()
    rng = np.random.default_rng(6)
    x = rng.standard_normal((1, 20, 20, 20, 16)) * 0.01 + 100.0
    mean, var, _ = jax.jit(lambda x: norm._stats(x, jnp.zeros(16, jnp.float32)))(jnp.asarray(x, jnp.float32))
    x32 = np.asarray(x, np.float32).astype(np.float64).reshape(-1, 16)  # what the kernel saw
    np.testing.assert_allclose(np.asarray(mean), x32.mean(0), rtol=3e-7)
    np.testing.assert_allclose(np.asarray(var), x32.var(0), rtol=1e-3)
    y = jnp.asarray(rng.standard_normal((3, 4, 5, 7)), jnp.float32)
    p = jnp.asarray(rng.standard_normal(7), jnp.float32)
    g = jax.jit(jax.grad(lambda y: jnp.sum(norm.channel_sum(y) * p)))(y)
    np.testing.assert_allclose(np.asarray(g), np.broadcast_to(np.asarray(p), y.shape), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.jit(norm.channel_sum)(y)), np.asarray(y).reshape(-1, 7).sum(0),
                               rtol=1e-5, atol=1e-5)


class _FlaxResBlock(nn.Module):
    """layers.ResBlock written with flax's own Conv and BatchNorm (conv + bias, then BatchNorm)."""
    features: int

    @nn.compact
    def __call__(self, x, train: bool):
        bn = lambda name: nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, name=name)
        conv = lambda k, name: nn.Conv(self.features, (k, k, k), padding="SAME", name=name)
        h = nn.relu(bn("bn1")(conv(3, "conv1")(x)))
        h = bn("bn2")(conv(3, "conv2")(h))
        x = bn("skip_bn")(conv(1, "skip_conv")(x))
        return nn.relu(h + x)


class _FlaxUpBlock(nn.Module):
    features: int

    @nn.compact
    def __call__(self, x, train: bool):
        y = nn.ConvTranspose(self.features, (2, 2, 2), (2, 2, 2), padding="VALID", name="deconv")(x)
        return nn.relu(nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, name="bn")(y))


@pytest.mark.parametrize("which", ["res", "up"])
def test_blocks_with_the_bias_in_the_batch_norm_equal_flax_layers(which):
    """layers.ResBlock / UpBlock (conv bias added inside the BatchNorm, the C++ kernels on CPU) ==
    the same blocks of flax's Conv + BatchNorm with the same variables: outputs, running statistics
    and every gradient (a conv bias's is 0 up to round-off in both), train and eval mode."""
    from sgf_jax.models import layers
    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.standard_normal((2, 6, 6, 6, 5)), jnp.float32)
    ours, ref = ((layers.ResBlock(8), _FlaxResBlock(8)) if which == "res"
                 else (layers.UpBlock(8), _FlaxUpBlock(8)))
    variables = ref.init(jax.random.PRNGKey(0), x, True)
    params = jax.tree.map(lambda p: p + 0.1 * jnp.asarray(rng.standard_normal(p.shape), p.dtype),
                          variables["params"])  # non-zero biases, scales away from 1
    assert jax.tree.structure(ours.init(jax.random.PRNGKey(0), x, True)) == jax.tree.structure(variables)
    probe = jnp.asarray(rng.standard_normal(ref.apply(variables, x, False).shape), jnp.float32)

    def loss(model, params, x, train):
        v = {"params": params, "batch_stats": variables["batch_stats"]}
        y, upd = model.apply(v, x, train, mutable=["batch_stats"])
        return jnp.sum(jnp.sin(y) * probe), upd

    for train in (True, False):
        (l1, u1), g1 = jax.jit(jax.value_and_grad(lambda p, x: loss(ours, p, x, train), (0, 1), has_aux=True))(params, x)
        (l2, u2), g2 = jax.jit(jax.value_and_grad(lambda p, x: loss(ref, p, x, train), (0, 1), has_aux=True))(params, x)
        np.testing.assert_allclose(float(l1), float(l2), rtol=1e-5, atol=1e-5)
        scale = max(float(np.max(np.abs(t))) for t in jax.tree.leaves(g2))  # round-off scale
        for a, b in zip(jax.tree.leaves((u1, g1)), jax.tree.leaves((u2, g2))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=2e-5 + 1e-5 * scale)


def test_statistics_kernels_are_bitwise_reproducible():
    """The statistics kernels add their per-chunk partial sums in chunk order: the same bits in
    every run, whichever thread takes which chunk."""
    kernels_or_skip()
    rng = np.random.default_rng(8)
    x = jnp.asarray(rng.normal(3.0, 2.0, size=(2, 16, 16, 16, 16)).astype(np.float32))  # 8192 rows
    g = jnp.asarray(rng.normal(size=x.shape).astype(np.float32))
    shift = jnp.asarray(rng.normal(size=(16,)).astype(np.float32))
    stats = jax.jit(lambda x, g, s: (norm._moments(x, s), norm._dots(g, x, s)))
    first = jax.tree.map(np.asarray, stats(x, g, shift))
    for _ in range(3):
        for a, b in zip(jax.tree.leaves(stats(x, g, shift)), jax.tree.leaves(first)):
            np.testing.assert_array_equal(np.asarray(a), b)


def test_training_on_an_empty_batch_is_refused_by_name():
    """Batch statistics of no values: a ValueError naming BatchNorm and the shape (it was a bare
    ZeroDivisionError); in evaluation mode an empty batch passes through."""
    bn = norm.BatchNorm(use_running_average=False)
    v = bn.init(jax.random.PRNGKey(0), jnp.ones((2, 3, 4)))
    with pytest.raises(ValueError, match=r"BatchNorm in training mode .* shape \(0, 3, 4\)"):
        bn.apply(v, jnp.ones((0, 3, 4)), mutable=["batch_stats"])
    assert norm.BatchNorm(use_running_average=True).apply(v, jnp.ones((0, 3, 4))).shape == (0, 3, 4)
