"""PyTorch peers of sgf_jax's PoseNet and VoxelNet, for benchmarks only (never imported by sgf_jax).

The same layers, widths and order as sgf_jax/models/posenet.py and voxelnet.py (SPEC 2, 3), written
in the style of the public V2V-PoseNet PyTorch code (NCDHW tensors, nn.Conv3d / BatchNorm3d), so
`benchmarks/networks.py` can time what a PyTorch user of this model would run on the same CPU.
"""
from __future__ import annotations

import torch
from torch import nn


def _init(module: nn.Module) -> nn.Module:
    """V2V initialisation: conv weights N(0, 0.001), bias 0."""
    for m in module.modules():
        if isinstance(m, (nn.Conv3d, nn.ConvTranspose3d)):
            nn.init.normal_(m.weight, 0, 0.001)
            nn.init.zeros_(m.bias)
    return module


class Basic(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int):
        super().__init__(nn.Conv3d(cin, cout, k, padding=(k - 1) // 2), nn.BatchNorm3d(cout),
                         nn.ReLU(inplace=True))


class Res(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.body = nn.Sequential(nn.Conv3d(cin, cout, 3, padding=1), nn.BatchNorm3d(cout),
                                  nn.ReLU(inplace=True), nn.Conv3d(cout, cout, 3, padding=1),
                                  nn.BatchNorm3d(cout))
        self.skip = (nn.Identity() if cin == cout else
                     nn.Sequential(nn.Conv3d(cin, cout, 1), nn.BatchNorm3d(cout)))

    def forward(self, x):
        return torch.relu(self.body(x) + self.skip(x))


class Up(nn.Sequential):
    def __init__(self, cin: int, cout: int):
        super().__init__(nn.ConvTranspose3d(cin, cout, 2, 2), nn.BatchNorm3d(cout),
                         nn.ReLU(inplace=True))


class V2VPoseNet(nn.Module):
    """(B, 1, G, G, G) -> (hand (B, 21, g, g, g), object (B, 8, g, g, g)), g = G / 2."""

    def __init__(self, num_hand: int = 21, num_obj: int = 8):
        super().__init__()
        self.front = nn.Sequential(Basic(1, 16, 7), nn.MaxPool3d(2), Res(16, 32), Res(32, 32),
                                   Res(32, 32))
        self.skip1 = Res(32, 32)
        self.enc1 = nn.Sequential(nn.MaxPool3d(2), Res(32, 64))
        self.skip2 = Res(64, 64)
        self.enc2 = nn.Sequential(nn.MaxPool3d(2), Res(64, 128), Res(128, 128), Res(128, 128))
        self.up2 = Up(128, 64)
        self.dec1 = Res(64, 64)
        self.up1 = Up(64, 32)
        self.back = nn.Sequential(Res(32, 32), Basic(32, 32, 1), Basic(32, 32, 1))
        self.hand = nn.Conv3d(32, num_hand, 1)
        self.obj = nn.Conv3d(32, num_obj, 1)
        _init(self)

    def forward(self, x):
        x = self.front(x)
        s1 = self.skip1(x)
        x = self.enc1(x)
        s2 = self.skip2(x)
        x = self.dec1(self.up2(self.enc2(x)) + s2)
        x = self.back(self.up1(x) + s1)
        return self.hand(x), self.obj(x)


class Inception(nn.Module):
    def __init__(self, cin: int, f1: int, f3: int, f5: int):
        super().__init__()
        self.branches = nn.ModuleList([Basic(cin, f, k) for f, k in ((f1, 1), (f3, 3), (f5, 5))])

    def forward(self, x):
        return torch.cat([b(x) for b in self.branches], 1)


class VoxelNet(nn.Module):
    """(B, 30, g, g, g) -> (logits (B, 2, g, g, g), F_V (B, 112, g/4, g/4, g/4))."""

    def __init__(self, cin: int = 30, num_out: int = 2):
        super().__init__()
        self.skip1 = Inception(cin, 8, 16, 32)
        self.enc1 = Inception(cin, 8, 16, 32)
        self.skip2 = Inception(56, 16, 32, 64)
        self.enc2 = Inception(56, 16, 32, 64)
        self.mid = Inception(112, 16, 32, 64)
        self.dec2 = Inception(112, 8, 16, 32)
        self.dec1 = Inception(56, 4, 10, 16)
        self.back = Basic(30, 11, 3)
        self.head = nn.Conv3d(11, num_out, 1)
        self.pool = nn.MaxPool3d(2, return_indices=True)
        self.unpool = nn.MaxUnpool3d(2)
        _init(self)

    def forward(self, x):
        s1 = self.skip1(x)
        x, a1 = self.pool(self.enc1(x))
        s2 = self.skip2(x)
        x, a2 = self.pool(self.enc2(x))
        f_v = self.mid(x)
        x = self.dec2(self.unpool(f_v, a2) + s2)
        x = self.dec1(self.unpool(x, a1) + s1)
        return self.head(self.back(x)), f_v
