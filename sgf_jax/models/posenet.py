"""PoseNet: V2V-PoseNet (Moon et al. 2018) with an extra object head (SPEC 2).

(vd_pose (B, G, G, G, 1), train) -> (hm_hand (B, g, g, g, 21), hm_obj (B, g, g, g, 8)), g = G / 2.
At G = 88 and width 1: 3,410,717 parameters (convolutions with bias + BatchNorm scale/bias).
"""
from __future__ import annotations

import dataclasses

import flax.linen as nn

from sgf_jax.models.common import compute_dtype
from sgf_jax.models.layers import BasicBlock, ResBlock, UpBlock, conv, max_pool


@dataclasses.dataclass(frozen=True)
class PoseNetConfig:
    """grid: input grid G (divisible by 8; output at G / 2). width: multiplier of 16/32/64/128.
    dtype: compute dtype 'float32' | 'bfloat16' (params stay float32). conv_impl: Conv3D impl."""
    grid: int = 88
    width: float = 1.0
    num_hand: int = 21
    num_obj: int = 8
    dtype: str = "float32"
    conv_impl: str = "auto"

    def __post_init__(self):
        if self.grid % 8 or self.grid <= 0:
            raise ValueError(f"PoseNetConfig.grid must be a positive multiple of 8, got {self.grid}")
        if self.width <= 0:
            raise ValueError(f"PoseNetConfig.width must be > 0, got {self.width}")
        compute_dtype(self.dtype)

    def ch(self, c: int) -> int:
        return max(1, int(round(c * self.width)))


class PoseNet(nn.Module):
    cfg: PoseNetConfig

    @nn.compact
    def __call__(self, vd_pose, train: bool = False):
        cfg = self.cfg
        g = cfg.grid
        if vd_pose.ndim != 5 or vd_pose.shape[1:4] != (g, g, g):
            raise ValueError(f"PoseNet expects (B, {g}, {g}, {g}, C), got {vd_pose.shape}")
        dt, impl, ch = compute_dtype(cfg.dtype), cfg.conv_impl, cfg.ch
        res = lambda c, name: ResBlock(ch(c), dt, impl, name=name)
        x = vd_pose.astype(dt)
        # front @G -> G/2
        x = BasicBlock(ch(16), 7, dt, impl, name="front_basic")(x, train)
        x = max_pool(x)
        for i, c in enumerate((32, 32, 32)):
            x = res(c, f"front_res{i}")(x, train)
        # encoder-decoder @G/2 .. G/8
        skip1 = res(32, "skip_res1")(x, train)
        x = res(64, "encoder_res1")(max_pool(x), train)
        skip2 = res(64, "skip_res2")(x, train)
        x = res(128, "encoder_res2")(max_pool(x), train)
        x = res(128, "mid_res")(x, train)
        x = res(128, "decoder_res2")(x, train)
        x = UpBlock(ch(64), dt, impl, name="decoder_up2")(x, train) + skip2
        x = res(64, "decoder_res1")(x, train)
        x = UpBlock(ch(32), dt, impl, name="decoder_up1")(x, train) + skip1
        # back + heads @G/2
        x = res(32, "back_res")(x, train)
        x = BasicBlock(ch(32), 1, dt, impl, name="back_basic1")(x, train)
        x = BasicBlock(ch(32), 1, dt, impl, name="back_basic2")(x, train)
        hm_hand = conv(cfg.num_hand, 1, dt, impl, "hand_head")(x)
        hm_obj = conv(cfg.num_obj, 1, dt, impl, "object_head")(x)
        return hm_hand.astype("float32"), hm_obj.astype("float32")
