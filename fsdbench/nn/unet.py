"""Temporal U-Net (Janner et al.'s diffuser, as used by MPD; mpd-reference §3.3), channels-last API.

forward(x [B, N, C_in], tau [N], cond [B, cond_dim]) -> [B, N, C_out]. The conditioning vector
(MPD: the sinusoidal time embedding; the UNet ablation: start, goal and time) passes through the
MLP Linear(cond_dim, 128) -> Mish -> Linear(128, 32) and enters every residual block additively.
N must be divisible by 2^(levels - 1): the network is tied to its grid, by construction.
"""

from __future__ import annotations

import torch
from torch import nn


class ConvBlock(nn.Sequential):
    def __init__(self, cin: int, cout: int, kernel: int = 5, groups: int = 8):
        super().__init__(nn.Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout), nn.Mish())


class ResidualTemporalBlock(nn.Module):
    def __init__(self, cin: int, cout: int, emb_dim: int, kernel: int = 5):
        super().__init__()
        self.block1 = ConvBlock(cin, cout, kernel)
        self.block2 = ConvBlock(cout, cout, kernel)
        self.emb = nn.Sequential(nn.Mish(), nn.Linear(emb_dim, cout))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x, emb):
        h = self.block1(x) + self.emb(emb)[:, :, None]
        return self.block2(h) + self.skip(x)


class TemporalUNet(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, base: int = 32,
                 mults: tuple[int, ...] = (1, 2, 4), kernel: int = 5, emb_dim: int = 32):
        super().__init__()
        self.init_args = dict(in_channels=in_channels, out_channels=out_channels, cond_dim=cond_dim,
                              base=base, mults=tuple(mults), kernel=kernel, emb_dim=emb_dim)
        dims = [in_channels] + [base * m for m in mults]
        self.levels = len(mults)
        self.cond_mlp = nn.Sequential(nn.Linear(cond_dim, 128), nn.Mish(), nn.Linear(128, emb_dim))
        self.downs = nn.ModuleList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = i == len(mults) - 1
            self.downs.append(nn.ModuleList([
                ResidualTemporalBlock(a, b, emb_dim, kernel), ResidualTemporalBlock(b, b, emb_dim, kernel),
                nn.Conv1d(b, b, 3, stride=2, padding=1) if not last else nn.Identity()]))
        mid = dims[-1]
        self.mid1 = ResidualTemporalBlock(mid, mid, emb_dim, kernel)
        self.mid2 = ResidualTemporalBlock(mid, mid, emb_dim, kernel)
        self.ups = nn.ModuleList()
        pairs = list(zip(dims[1:-1], dims[2:], strict=True))[::-1]  # (dim_in, dim_out) reversed
        for a, b in pairs:
            self.ups.append(nn.ModuleList([
                ResidualTemporalBlock(2 * b, a, emb_dim, kernel), ResidualTemporalBlock(a, a, emb_dim, kernel),
                nn.ConvTranspose1d(a, a, 4, stride=2, padding=1)]))
        self.head = nn.Sequential(ConvBlock(base, base, kernel), nn.Conv1d(base, out_channels, 1))

    def multiple(self) -> int:
        return 2 ** (self.levels - 1)

    def forward(self, x: torch.Tensor, tau: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        emb = self.cond_mlp(cond)
        h = x.transpose(1, 2)
        skips = []
        for b1, b2, down in self.downs:
            h = b2(b1(h, emb), emb)
            skips.append(h)
            h = down(h)
        h = self.mid2(self.mid1(h, emb), emb)
        # one up level fewer than down levels, as in diffuser: the full-resolution skip is never used, so
        # everything the head sees has passed through the first stride-2 downsample
        for b1, b2, up in self.ups:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(b2(b1(h, emb), emb))
        return self.head(h).transpose(1, 2)
