"""Per-channel sums for channel-last voxel features, and the two layers built on them: a conv bias
add and BatchNorm with the same values, gradients and variables as flax's, in less time.

XLA:CPU reduces a channel-last (N, C) array over N slowly when C is small (the voxel CNNs have
8-64 channels): a (8, 32^3, 8) float32 sum takes 1.2 ms that way and 0.4 ms as a (N / R, R * C)
row-major sum followed by a small (R, C) one (`channel_sum`, R * C about 256). The backward of a
bias add and BatchNorm's statistics and backward are such sums, and autodiff of flax's BatchNorm
writes them in the slow form; here each layer is a `jax.custom_vjp` whose backward uses
`channel_sum` (benchmarks/batch_norm.py: figures in benchmarks/README.md). The values are the same
arithmetic as flax's (E[x^2] - E[x]^2 variance clipped at 0, float32 statistics for bfloat16 inputs)
summed in another order, in x's dtype promoted to at least float32; the gradients are the textbook BatchNorm backward (tests compare both with
flax's). Traced for a GPU, `channel_sum` is one plain reduction: the (N / R, R * C) reshape pins
the array to a channel-last physical layout, while XLA runs 3D convolutions channel-first on
Hopper, so that form cost a transpose on each side of every cuDNN convolution; PoseNet's paper-config
bfloat16 step compiled for an H100 moved 112.8 GB per step with it and 57.8 GB without
(benchmarks/gpu_roofline.py --compile, benchmarks/README.md).

On one CPU device, in float32, the sums run on the project's C++ kernels instead
(cpu_kernels.py, built on first use): XLA:CPU still makes a reduction with a fused elementwise
producer (x * x for the variance, g * (x - mean) in the backward) a slow loop (3-6 GB/s here,
10-20 ms per BatchNorm of PoseNet's 88^3 x 16 layer), while the kernels read the array once at
memory speed, summing blocks in double and the variance about a pivot (no E[x^2] - E[x]^2
cancellation). Pure XLA as above elsewhere, for other dtypes, and inside conv3d.portable().
A convolution's bias before a BatchNorm is added inside it (`shift`, batch_norm_shifted), which
saves the separate bias pass over the array.
"""
from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from sgf_jax.models import cpu_kernels


def _kernels(x) -> bool:
    """Whether x's channel sums run on the C++ kernels (float32, one CPU device, not portable())."""
    return x.ndim >= 2 and x.size > 0 and cpu_kernels.usable(x.dtype)


def _ffi_stats(target, *args):
    if cpu_kernels.load() is None:  # registers the targets (cached); callers checked _kernels()
        raise RuntimeError("sgf_jax's C++ CPU kernels are not available")
    c = args[-1].shape[0]
    out = (jax.ShapeDtypeStruct((c,), jnp.float32),) * 2
    return jax.ffi.ffi_call(target, out, vmap_method="sequential")(*args)


def _moments(x, shift):
    """C++ kernel: (sum of v, centred sum of squares of v) over every axis but the last, v = x + shift."""
    return _ffi_stats(cpu_kernels.MOMENTS_TARGET, x, shift)


def _dots(g, x, shift):
    """C++ kernel: (sum of g, sum of g * (x + shift)) over every axis but the last."""
    return _ffi_stats(cpu_kernels.DOTS_TARGET, g, x, shift)


def _summed(x):
    """channel_sum by the C++ kernel; differentiable (its transpose is a broadcast)."""
    shape, dtype = x.shape, x.dtype

    @jax.custom_vjp
    def total(x):
        return _moments(x, jnp.zeros(shape[-1:], dtype))[0]

    def bwd(_, g):
        return (jnp.broadcast_to(g.astype(dtype), shape),)

    total.defvjp(lambda x: (total(x), None), bwd)
    return total(x)


def channel_sum(x):
    """(B, ..., C) -> (C,) sum over every axis but the last, accumulated in at least float32,
    through a row-major (rows, R * C) layout on a CPU (or the C++ kernel), one reduction when
    traced for a GPU (module docstring). R divides the positions per example, so a batch sharded on
    its first axis stays sharded along the rows."""
    if _kernels(x):
        return _summed(x)
    if cpu_kernels.trace_platform() != "cpu":
        return x.sum(tuple(range(x.ndim - 1)), dtype=_stat_dtype(x))
    c = x.shape[-1]
    per_example = x.size // (c * x.shape[0]) if x.ndim > 1 and x.shape[0] else 1
    r = max(1, 256 // c)
    while r > 1 and per_example % r:
        r //= 2
    rows = x.reshape(-1, r * c).sum(0, dtype=_stat_dtype(x))
    return rows.reshape(r, c).sum(0)


@jax.custom_vjp
def add_bias(y, bias):
    """y (..., C) + bias (C,); the bias gradient by `channel_sum`."""
    return y + bias


def _add_bias_fwd(y, bias):
    return y + bias, None


def _add_bias_bwd(_, g):
    return g, channel_sum(g).astype(g.dtype)


add_bias.defvjp(_add_bias_fwd, _add_bias_bwd)


def _stat_dtype(x):
    return jnp.promote_types(x.dtype, jnp.float32)  # as flax: float32 for half precision


def _stats(x, shift):
    """(mean, biased variance, 1 / count) of x + shift over every axis but the channels, >= float32."""
    if x.size == 0:
        raise ValueError(f"BatchNorm in training mode needs at least one value per channel to take "
                         f"batch statistics from; got an input of shape {tuple(x.shape)}")
    inv_n = 1.0 / (x.size // x.shape[-1])
    if _kernels(x) and shift.dtype == x.dtype:
        total, centred = _moments(x, shift)
        return total * inv_n, centred * inv_n, inv_n
    xf = x.astype(_stat_dtype(x)) + shift
    mean = channel_sum(xf) * inv_n
    var = jnp.maximum(channel_sum(xf * xf) * inv_n - mean * mean, 0.0)
    return mean, var, inv_n


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def batch_norm_shifted(x, shift, scale, bias, epsilon: float, out_dtype: Any):
    """BatchNorm of x + shift on the batch statistics: (x (..., C), shift, scale, bias (C,)) ->
    (y in out_dtype, mean (C,), biased var (C,)); statistics in x's dtype promoted to >= float32.

    `shift` is the bias of the convolution before the BatchNorm, added here instead of in its own
    pass over the array (the statistics kernel and the normalisation read x once each). Its
    gradient is exact and free: the sum over positions of the gradient w.r.t. x + shift, which is
    the mean output's cotangent (the normalised terms sum to zero), where autodiff of `(conv + b)`
    then BatchNorm returns that value plus round-off."""
    return _bn_fwd(x, shift, scale, bias, epsilon, out_dtype)[0]


def _bn_fwd(x, shift, scale, bias, epsilon, out_dtype):
    mean, var, inv_n = _stats(x, shift)
    inv = jax.lax.rsqrt(var + epsilon)
    centre = mean - shift  # x - centre = (x + shift) - mean
    y = ((x.astype(mean.dtype) - centre) * (inv * scale) + bias).astype(out_dtype)
    return (y, mean, var), (x, shift, centre, inv, scale)


def _bn_bwd(epsilon, out_dtype, res, g):
    x, shift, centre, inv, scale = res
    gy, g_mean, g_var = (t.astype(centre.dtype) for t in g)
    inv_n = 1.0 / (x.size // x.shape[-1])
    centred = x.astype(centre.dtype) - centre
    xhat = centred * inv
    if _kernels(x) and gy.dtype == x.dtype:
        sum_g, sum_gc = _dots(gy, x, -centre)  # sum of gy, sum of gy * (x + shift - mean)
        sum_gx = sum_gc * inv
    else:
        sum_g, sum_gx = channel_sum(gy), channel_sum(gy * xhat)
    dx = (scale * inv) * (gy - inv_n * sum_g - inv_n * xhat * sum_gx)
    # the mean / var outputs (running statistics) are differentiable too, if rarely used so
    dx = dx + inv_n * g_mean + (2.0 * inv_n) * g_var * centred
    # d shift = sum of dx over positions: the normalised terms and the centred ones sum to 0
    return dx.astype(x.dtype), g_mean.astype(shift.dtype), sum_gx, sum_g


batch_norm_shifted.defvjp(_bn_fwd, _bn_bwd)


def batch_norm_train(x, scale, bias, epsilon: float, out_dtype: Any):
    """BatchNorm on the batch statistics: (x (..., C), scale (C,), bias (C,)) -> (y in out_dtype,
    mean (C,), biased var (C,)); statistics in x's dtype promoted to at least float32."""
    return batch_norm_shifted(x, jnp.zeros(x.shape[-1:], x.dtype), scale, bias, epsilon, out_dtype)


class BatchNorm(nn.Module):
    """flax.linen.BatchNorm over the channels of (B, ..., C), its variables and update rule
    (params 'scale', 'bias'; batch_stats 'mean', 'var'; ra = momentum * ra + (1 - momentum) *
    batch value, the biased variance), feature axis last, no cross-device axis_name (under jit the
    batch statistics are global: XLA inserts the collectives). Output dtype: ``dtype``, else the
    promotion of x with the float32 parameters, as flax.

    ``shift`` (C,), if given, is added to x first: BatchNorm(conv(x) + b) as
    ``BatchNorm(...)(conv_without_bias, shift=b)``, one pass over the array fewer (batch_norm_shifted)."""

    use_running_average: bool
    momentum: float = 0.99
    epsilon: float = 1e-5
    dtype: Any = None
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, shift=None):
        c = x.shape[-1]
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        scale = self.param("scale", nn.initializers.ones, (c,), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (c,), self.param_dtype)
        out_dtype = self.dtype or jnp.result_type(x, scale)
        ct = _stat_dtype(x)
        shift = jnp.zeros((c,), x.dtype) if shift is None else jnp.asarray(shift)
        if shift.shape != (c,):
            raise ValueError(f"BatchNorm shift must be ({c},), got {shift.shape}")
        if self.use_running_average:
            inv = jax.lax.rsqrt(ra_var.value + self.epsilon)
            centre = ra_mean.value - shift.astype(ct)
            return ((x.astype(ct) - centre) * (inv * scale) + bias).astype(out_dtype)
        shift = shift.astype(x.dtype) if _kernels(x) else shift.astype(ct)
        y, mean, var = batch_norm_shifted(x, shift, scale.astype(ct), bias.astype(ct), self.epsilon,
                                          jnp.dtype(out_dtype))
        if not self.is_initializing():
            ra_mean.value = self.momentum * ra_mean.value + (1.0 - self.momentum) * mean
            ra_var.value = self.momentum * ra_var.value + (1.0 - self.momentum) * var
        return y
