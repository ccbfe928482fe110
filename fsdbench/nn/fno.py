"""Neural operators over trajectories: DST-FNO (the paper's) and the periodic FFT-FNO ablation.

Input: x̃_t on a grid [B, N, C] (zero-end function values), τ [N], a conditioning vector
[B, cond_dim] (start, goal, time embedding). Output: a function on the same grid [B, N, C_out].
Every operation is pointwise in τ or spectral, so the model runs at any N >= 3.
"""

from __future__ import annotations

import torch
from torch import nn

from fsdbench.nn.layers import DSTSpectralConv, FFTSpectralConv, FiLM


class SpectralOperator(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, width: int = 64,
                 layers: int = 4, modes: int = 32, projection: int = 128, basis: str = "dst"):
        super().__init__()
        self.init_args = dict(in_channels=in_channels, out_channels=out_channels, cond_dim=cond_dim,
                              width=width, layers=layers, modes=modes, projection=projection, basis=basis)
        conv = {"dst": DSTSpectralConv, "fft": FFTSpectralConv}[basis]
        self.basis = basis
        self.lift = nn.Linear(in_channels + 1, width)  # + the τ channel
        self.spectral = nn.ModuleList(conv(width, modes) for _ in range(layers))
        self.pointwise = nn.ModuleList(nn.Linear(width, width) for _ in range(layers))
        self.films = nn.ModuleList(FiLM(cond_dim, width) for _ in range(layers))
        self.project = nn.Sequential(nn.Linear(width, projection), nn.GELU(), nn.Linear(projection, out_channels))
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor, tau: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        B, N, _ = x.shape
        # lift([x, τ]) without materialising the concatenation: the τ column enters as a rank-1 term
        w = self.lift.weight
        u = torch.addmm(self.lift.bias, x.reshape(B * N, -1), w[:, :-1].t()).view(B, N, -1)
        u = u + tau.to(x.dtype)[None, :, None] * w[:, -1]  # batch-major [B, N, c] throughout
        c = u.shape[-1]
        last = len(self.spectral) - 1
        for i, (spec, w, film) in enumerate(zip(self.spectral, self.pointwise, self.films, strict=True)):
            gamma, delta = film.net(cond)[:, None, :].chunk(2, dim=-1)  # FiLM, broadcast over the grid
            v = torch.addmm(spec(u, tau).reshape(B * N, c), u.view(B * N, c), w.weight.t()).view(B, N, c)
            v = torch.addcmul(delta + (1 + gamma) * w.bias, v, 1 + gamma)  # (v + bias)(1 + γ) + δ
            u = v if i == last else self.act(v)
        return self.project(u)
