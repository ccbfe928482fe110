"""Small layer modules: FiLM conditioning, the endpoint line, DST and FFT spectral convolutions."""

from __future__ import annotations

import torch
from torch import nn

from fsdbench import spectral


class FiLM(nn.Module):
    """γ, δ ∈ R^c from a conditioning vector (an MLP per layer, as in the paper §IV)."""

    def __init__(self, cond_dim: int, channels: int, hidden: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(cond_dim, hidden), nn.GELU(), nn.Linear(hidden, 2 * channels))
        # start as the identity map (γ = 1, δ = 0) so conditioning is learned as a perturbation
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, u: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        gamma, delta = self.net(cond).chunk(2, dim=-1)
        return u * (1 + gamma[:, None, :]) + delta[:, None, :]


def endpoint_line(u: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """(1 − τ) u(0) + τ u(1), channel-wise, for u [B, N, c]."""
    t = tau[None, :, None]
    return (1 - t) * u[:, :1, :] + t * u[:, -1:, :]


# The spectral layers below take features batch-major, u [B, N, c], the layout of the lift, the
# pointwise layers and the projection, so the operator never transposes its features. The analysis
# and synthesis are one sine matrix applied to every sample (a broadcast batched GEMM, B products of
# (K+2) × N by N × c), faster than one GEMM on grid-major features because each sample's block
# stays in cache (docs/decisions.md: dst-fno-layout). Only the per-mode mixing wants mode-major
# coefficients, a transposed copy of K·B·c numbers.

class DSTSpectralConv(nn.Module):
    """S⁻¹(R · S(u − line)) + line with a real kernel R ∈ R^{K×c×c} on the first K sine modes.

    Features with nonzero endpoints are zero-end projected before S and the line is added back
    after S⁻¹ (paper §IV-C), so the layer is defined for any function and any N. The projection is
    folded into the analysis matrix and the line into the synthesis matrix
    (`spectral.zero_end_analysis_with_ends_matrix`, `spectral.synthesis_with_line_matrix`), both on
    the uniform grid τ_j = j/(N−1) that every caller passes as `tau`.
    """

    def __init__(self, channels: int, modes: int):
        super().__init__()
        self.modes = modes
        scale = 1.0 / channels
        self.weight = nn.Parameter(scale * torch.randn(modes, channels, channels))

    def forward(self, u: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """u [B, N, c] → [B, N, c]."""
        B, N, c = u.shape
        K = min(self.modes, N - 2)  # modes above N−2 alias on an N-point grid
        # [b; u(0); u(1)] = [Z; e₀ᵀ; e_{N−1}ᵀ] u, then Sᵀ R b + line(u) = [Sᵀ | 1−τ | τ] [R b; u(0); u(1)]:
        # one GEMM each way. (A separate rank-2 product for the line cost as much as the synthesis,
        # and slicing u's end rows made autograd write full-size zero gradients.)
        coeffs, ends = torch.matmul(spectral.zero_end_analysis_with_ends_matrix(N, K, u.dtype, u.device),
                                    u).split([K, 2], dim=1)
        mixed = torch.bmm(coeffs.transpose(0, 1), self.weight[:K])  # per-mode c×c mixing, [K, B, c]
        synth = spectral.synthesis_with_line_matrix(N, K, u.dtype, u.device)
        return torch.matmul(synth, torch.cat([mixed.transpose(0, 1), ends], dim=1))


class FFTSpectralConv(nn.Module):
    """FFT⁻¹(R · FFT u) with complex weights on the first K Fourier modes (periodic; the FNO ablation).

    Uses the "forward" normalisation so coefficients are resolution-invariant."""

    def __init__(self, channels: int, modes: int):
        super().__init__()
        self.modes = modes
        scale = 1.0 / channels
        self.weight = nn.Parameter(scale * torch.randn(modes, channels, channels, dtype=torch.cfloat))

    def forward(self, u: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """u [B, N, c] → [B, N, c]."""
        B, N, c = u.shape
        K = min(self.modes, N // 2 + 1)
        f = torch.fft.rfft(u, dim=1, norm="forward")[:, :K]  # [B, K, c]
        f = torch.bmm(f.transpose(0, 1), self.weight[:K].to(f.dtype))  # [K, B, c]
        out = torch.zeros(B, N // 2 + 1, c, dtype=f.dtype)
        out[:, :K] = f.transpose(0, 1)
        return torch.fft.irfft(out, n=N, dim=1, norm="forward")
