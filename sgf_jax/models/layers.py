"""V2V-style 3D blocks (SPEC 2), channel-last (B, X, Y, Z, C).

Basic(k) = conv k^3 'same' + BN + ReLU;  Res(a->b) = [conv3-BN-ReLU-conv3-BN] + skip, ReLU;
Pool = max-pool 2;  Up(a->b) = transposed conv k2 s2 + BN + ReLU;  Inception = parallel 1/3/5 Basic.
Convolutions are initialised N(0, 0.001) with zero bias (V2V); BatchNorm scale 1 / bias 0 and
PyTorch's momentum 0.1 (flax momentum 0.9), eps 1e-5. `train` selects batch statistics (and
updates 'batch_stats'); eval uses the running averages.
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from sgf_jax.models.common import v2v_normal
from sgf_jax.models.conv3d import Conv3D, ConvTranspose3D
from sgf_jax.models.norm import BatchNorm


def conv(features: int, kernel: int, dtype, impl: str, name: str | None = None) -> Conv3D:
    """A 'same' 3D conv with the V2V initialisation."""
    return Conv3D(features, kernel, padding="SAME", kernel_init=v2v_normal, dtype=dtype,
                  impl=impl, name=name)


def conv_bn(x, conv_mod, bn_mod):
    """bn_mod(conv_mod(x)), the conv's bias added inside the BatchNorm (one pass fewer; the same
    function and parameters: norm.batch_norm_shifted)."""
    y, bias = conv_mod(x, defer_bias=True)
    return bn_mod(y, shift=bias)


def batch_norm(train: bool, dtype, name: str | None = None) -> BatchNorm:
    """flax's BatchNorm semantics and variables, with channel sums XLA:CPU runs fast (models.norm)."""
    return BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, dtype=dtype,
                     name=name)


class BasicBlock(nn.Module):
    """conv k^3 + BN + ReLU;  (B, X, Y, Z, Cin) -> (B, X, Y, Z, features)."""
    features: int
    kernel: int = 3
    dtype: Any = jnp.float32
    impl: str = "auto"

    @nn.compact
    def __call__(self, x, train: bool):
        x = conv_bn(x, conv(self.features, self.kernel, self.dtype, self.impl, "conv"),
                    batch_norm(train, self.dtype, "bn"))
        return nn.relu(x)


class ResBlock(nn.Module):
    """relu([conv3-BN-ReLU-conv3-BN](x) + skip(x)), skip = identity or conv1+BN;  -> (..., features)."""
    features: int
    dtype: Any = jnp.float32
    impl: str = "auto"

    @nn.compact
    def __call__(self, x, train: bool):
        h = conv_bn(x, conv(self.features, 3, self.dtype, self.impl, "conv1"),
                    batch_norm(train, self.dtype, "bn1"))
        h = conv_bn(nn.relu(h), conv(self.features, 3, self.dtype, self.impl, "conv2"),
                    batch_norm(train, self.dtype, "bn2"))
        if x.shape[-1] != self.features:
            x = conv_bn(x, conv(self.features, 1, self.dtype, self.impl, "skip_conv"),
                        batch_norm(train, self.dtype, "skip_bn"))
        return nn.relu(h + x)


class UpBlock(nn.Module):
    """Transposed conv k2 s2 + BN + ReLU;  (B, X, Y, Z, Cin) -> (B, 2X, 2Y, 2Z, features)."""
    features: int
    dtype: Any = jnp.float32
    impl: str = "auto"

    @nn.compact
    def __call__(self, x, train: bool):
        up = ConvTranspose3D(self.features, 2, 2, kernel_init=v2v_normal, dtype=self.dtype,
                             impl=self.impl, name="deconv")
        return nn.relu(conv_bn(x, up, batch_norm(train, self.dtype, "bn")))


class InceptionBlock(nn.Module):
    """Parallel Basic(1), Basic(3), Basic(5) branches, concatenated;  -> (..., f1 + f3 + f5)."""
    f1: int
    f3: int
    f5: int
    dtype: Any = jnp.float32
    impl: str = "auto"

    @nn.compact
    def __call__(self, x, train: bool):
        outs = [BasicBlock(f, k, self.dtype, self.impl, name=f"branch{k}")(x, train)
                for f, k in ((self.f1, 1), (self.f3, 3), (self.f5, 5))]
        return jnp.concatenate(outs, axis=-1)


def max_pool(x, size: int = 2):
    """Max-pool by `size` (stride = size, floor), (B, X, Y, Z, C) -> (B, X//s, Y//s, Z//s, C)."""
    b, *spatial, c = x.shape
    out = [d // size for d in spatial]
    if min(out) < 1:
        raise ValueError(f"max_pool({size}) of spatial size {tuple(spatial)}")
    x = x[:, :out[0] * size, :out[1] * size, :out[2] * size]
    x = x.reshape(b, out[0], size, out[1], size, out[2], size, c)
    return x.max(axis=(2, 4, 6))


def max_pool_with_argmax(x):
    """2-pool returning (pooled (B, X/2, Y/2, Z/2, C), argmax (B, X/2, Y/2, Z/2, C) in [0, 8)).

    The argmax is the first maximum of each 2x2x2 window in (x, y, z) raster order, as torch's
    max_pool3d(return_indices=True) picks it. Needs even spatial sizes.
    """
    b, nx, ny, nz, c = x.shape
    if nx % 2 or ny % 2 or nz % 2:
        raise ValueError(f"max_pool_with_argmax needs even spatial sizes, got {(nx, ny, nz)}")
    w = x.reshape(b, nx // 2, 2, ny // 2, 2, nz // 2, 2, c)
    w = w.transpose(0, 1, 3, 5, 7, 2, 4, 6).reshape(b, nx // 2, ny // 2, nz // 2, c, 8)
    return w.max(-1), jnp.argmax(w, axis=-1)


def max_unpool(x, argmax):
    """Inverse of max_pool_with_argmax: each value placed at its window's argmax, zeros elsewhere.

    x, argmax: (B, X, Y, Z, C) -> (B, 2X, 2Y, 2Z, C).
    """
    b, nx, ny, nz, c = x.shape
    onehot = jnp.arange(8) == argmax[..., None]  # (B, X, Y, Z, C, 8)
    w = jnp.where(onehot, x[..., None], jnp.zeros((), x.dtype)).reshape(b, nx, ny, nz, c, 2, 2, 2)
    return w.transpose(0, 1, 5, 2, 6, 3, 7, 4).reshape(b, 2 * nx, 2 * ny, 2 * nz, c)
