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
flax's). Not measured on a GPU, where XLA's plain reductions are fast already.
"""
from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


def channel_sum(x):
    """(B, ..., C) -> (C,) sum over every axis but the last, accumulated in at least float32,
    through a row-major (rows, R * C) layout. R divides the positions per example, so a batch
    sharded on its first axis stays sharded along the rows."""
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


def _stats(x):
    """(mean, biased variance, 1 / count) over every axis but the channels, >= float32."""
    inv_n = 1.0 / (x.size // x.shape[-1])
    xf = x.astype(_stat_dtype(x))
    mean = channel_sum(xf) * inv_n
    var = jnp.maximum(channel_sum(xf * xf) * inv_n - mean * mean, 0.0)
    return mean, var, inv_n


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def batch_norm_train(x, scale, bias, epsilon: float, out_dtype: Any):
    """BatchNorm on the batch statistics: (x (..., C), scale (C,), bias (C,)) -> (y in out_dtype,
    mean (C,), biased var (C,)); statistics in x's dtype promoted to at least float32."""
    return _bn_fwd(x, scale, bias, epsilon, out_dtype)[0]


def _bn_fwd(x, scale, bias, epsilon, out_dtype):
    mean, var, inv_n = _stats(x)
    inv = jax.lax.rsqrt(var + epsilon)
    y = ((x.astype(mean.dtype) - mean) * (inv * scale) + bias).astype(out_dtype)
    return (y, mean, var), (x, mean, inv, scale)


def _bn_bwd(epsilon, out_dtype, res, g):
    x, mean, inv, scale = res
    gy, g_mean, g_var = (t.astype(mean.dtype) for t in g)
    inv_n = 1.0 / (x.size // x.shape[-1])
    centred = x.astype(mean.dtype) - mean
    xhat = centred * inv
    sum_g, sum_gx = channel_sum(gy), channel_sum(gy * xhat)
    dx = (scale * inv) * (gy - inv_n * sum_g - inv_n * xhat * sum_gx)
    # the mean / var outputs (running statistics) are differentiable too, if rarely used so
    dx = dx + inv_n * g_mean + (2.0 * inv_n) * g_var * centred
    return dx.astype(x.dtype), sum_gx, sum_g


batch_norm_train.defvjp(_bn_fwd, _bn_bwd)


class BatchNorm(nn.Module):
    """flax.linen.BatchNorm over the channels of (B, ..., C), its variables and update rule
    (params 'scale', 'bias'; batch_stats 'mean', 'var'; ra = momentum * ra + (1 - momentum) *
    batch value, the biased variance), feature axis last, no cross-device axis_name (under jit the
    batch statistics are global: XLA inserts the collectives). Output dtype: ``dtype``, else the
    promotion of x with the float32 parameters, as flax."""

    use_running_average: bool
    momentum: float = 0.99
    epsilon: float = 1e-5
    dtype: Any = None
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        scale = self.param("scale", nn.initializers.ones, (c,), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (c,), self.param_dtype)
        out_dtype = self.dtype or jnp.result_type(x, scale)
        if self.use_running_average:
            inv = jax.lax.rsqrt(ra_var.value + self.epsilon)
            return ((x.astype(_stat_dtype(x)) - ra_mean.value) * (inv * scale) + bias).astype(out_dtype)
        ct = _stat_dtype(x)
        y, mean, var = batch_norm_train(x, scale.astype(ct), bias.astype(ct), self.epsilon,
                                        jnp.dtype(out_dtype))
        if not self.is_initializing():
            ra_mean.value = self.momentum * ra_mean.value + (1.0 - self.momentum) * mean
            ra_var.value = self.momentum * ra_var.value + (1.0 - self.momentum) * var
        return y
