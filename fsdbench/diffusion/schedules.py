"""Noise schedules ᾱ(t) on continuous t in [0, 1] (t = 0 clean, t = 1 pure noise)."""

from __future__ import annotations

import math

ALPHA_BAR_MIN = 1e-4
ALPHA_BAR_MAX = 0.9999


def cosine_alpha_bar(t):
    """Cosine schedule (Nichol & Dhariwal, s = 0.008), clamped to [1e-4, 0.9999]."""
    import torch

    s = 0.008
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2 / math.cos(s / (1 + s) * math.pi / 2) ** 2
    return f.clamp(ALPHA_BAR_MIN, ALPHA_BAR_MAX)


def exponential_betas(n: int, beta_start: float = 1e-4, beta_end: float = 1.0):
    """MPD's exponential (geometric) beta schedule for n discrete steps."""
    import torch

    i = torch.arange(n, dtype=torch.float64)
    return beta_start * (beta_end / beta_start) ** (i / (n - 1))


def discrete_cosine_alpha_bar(n: int):
    """ᾱ at discrete steps 1..n of the cosine schedule (MPD-Splines: 100 training steps)."""
    import torch

    t = torch.arange(1, n + 1, dtype=torch.float64) / n
    return cosine_alpha_bar(t)


def timestep_embedding(t, dim: int, max_period: float = 10_000.0):
    """Sinusoidal embedding [..., dim] of a (continuous or integer) time t [...]."""
    import torch

    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
    args = t.float()[..., None] * 1000.0 * freqs if t.is_floating_point() else t.float()[..., None] * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
