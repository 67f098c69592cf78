"""VoxelNet (SPEC 3; HandVoxNet V2S-style Inception encoder-decoder, two shape channels).

(x (B, g, g, g, 30), train) -> (logits (B, g, g, g, 2) [hand, object], F_V (B, g/4, g/4, g/4, C)).
x = V_D at g (+) 21 hand + 8 object heatmaps. Encoder: Inception(8,16,32) @g, max-pool,
Inception(16,32,64) @g/2, max-pool, Inception(16,32,64) @g/4 (= F_V, C = 112 at width 1);
decoder: max-unpool with the pooling argmax + additive Inception skips, Inception(8,16,32) @g/2,
Inception(4,10,16) @g; back: Basic(11, k3), then a 1^3 conv to the 2 logit channels (no BN/ReLU:
these are logits for a sigmoid + BCE). About 2.9 M parameters at width 1.
"""
from __future__ import annotations

import dataclasses

import flax.linen as nn

from sgf_jax.models.common import compute_dtype
from sgf_jax.models.layers import (BasicBlock, InceptionBlock, conv, max_pool_with_argmax,
                                   max_unpool)


@dataclasses.dataclass(frozen=True)
class VoxelNetConfig:
    """grid: g (divisible by 4). in_channels: 1 + 21 + 8. width: multiplier of the branch widths.
    num_out: logit channels (hand, object). dtype / conv_impl as PoseNetConfig."""
    grid: int = 44
    in_channels: int = 30
    width: float = 1.0
    num_out: int = 2
    dtype: str = "float32"
    conv_impl: str = "auto"

    def __post_init__(self):
        if self.grid % 4 or self.grid <= 0:
            raise ValueError(f"VoxelNetConfig.grid must be a positive multiple of 4, got {self.grid}")
        if self.width <= 0:
            raise ValueError(f"VoxelNetConfig.width must be > 0, got {self.width}")
        compute_dtype(self.dtype)

    def ch(self, *cs: int) -> tuple[int, ...]:
        return tuple(max(1, int(round(c * self.width))) for c in cs)

    @property
    def fv_channels(self) -> int:
        """Channels of F_V (the bottleneck)."""
        return sum(self.ch(16, 32, 64))


class VoxelNet(nn.Module):
    cfg: VoxelNetConfig

    @nn.compact
    def __call__(self, x, train: bool = False):
        cfg = self.cfg
        g = cfg.grid
        if x.ndim != 5 or x.shape[1:] != (g, g, g, cfg.in_channels):
            raise ValueError(f"VoxelNet expects (B, {g}, {g}, {g}, {cfg.in_channels}), got {x.shape}")
        dt, impl = compute_dtype(cfg.dtype), cfg.conv_impl
        inc = lambda cs, name: InceptionBlock(*cfg.ch(*cs), dtype=dt, impl=impl, name=name)
        x = x.astype(dt)
        skip1 = inc((8, 16, 32), "skip1")(x, train)  # @g
        x, arg1 = max_pool_with_argmax(inc((8, 16, 32), "encoder1")(x, train))  # @g/2
        skip2 = inc((16, 32, 64), "skip2")(x, train)
        x, arg2 = max_pool_with_argmax(inc((16, 32, 64), "encoder2")(x, train))  # @g/4
        f_v = inc((16, 32, 64), "mid")(x, train)  # bottleneck F_V
        x = inc((8, 16, 32), "decoder2")(max_unpool(f_v, arg2) + skip2, train)  # @g/2
        x = inc((4, 10, 16), "decoder1")(max_unpool(x, arg1) + skip1, train)  # @g
        x = BasicBlock(cfg.ch(11)[0], 3, dt, impl, name="back")(x, train)
        logits = conv(cfg.num_out, 1, dt, impl, "head")(x)
        return logits.astype("float32"), f_v
