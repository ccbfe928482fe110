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


# The spectral layers below take features grid-major, u [N, B, c] (contiguous), so that u.view(N, B·c)
# is a plain matrix: analysis, synthesis and the endpoint line are then single GEMMs with no copies
# (SpectralOperator keeps this layout through all its layers).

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
        """u [N, B, c] → [N, B, c]."""
        N, B, c = u.shape
        K = min(self.modes, N - 2)  # modes above N−2 alias on an N-point grid
        # [b; u(0); u(1)] = [Z; e₀ᵀ; e_{N−1}ᵀ] u, then Sᵀ R b + line(u) = [Sᵀ | 1−τ | τ] [R b; u(0); u(1)]:
        # one GEMM each way. (A separate rank-2 product for the line cost as much as the synthesis,
        # and slicing u's end rows made autograd write full-size zero gradients.)
        coeffs, ends = (spectral.zero_end_analysis_with_ends_matrix(N, K, u.dtype, u.device)
                        @ u.reshape(N, B * c)).split([K, 2])
        mixed = torch.bmm(coeffs.view(K, B, c), self.weight[:K]).view(K, B * c)  # per-mode c×c mixing
        synth = spectral.synthesis_with_line_matrix(N, K, u.dtype, u.device)
        return (synth @ torch.cat([mixed, ends])).view(N, B, c)


class FFTSpectralConv(nn.Module):
    """FFT⁻¹(R · FFT u) with complex weights on the first K Fourier modes (periodic; the FNO ablation).

    Uses the "forward" normalisation so coefficients are resolution-invariant."""

    def __init__(self, channels: int, modes: int):
        super().__init__()
        self.modes = modes
        scale = 1.0 / channels
        self.weight = nn.Parameter(scale * torch.randn(modes, channels, channels, dtype=torch.cfloat))

    def forward(self, u: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """u [N, B, c] → [N, B, c]."""
        N, B, c = u.shape
        K = min(self.modes, N // 2 + 1)
        f = torch.fft.rfft(u, dim=0, norm="forward")[:K]  # [K, B, c]
        f = torch.bmm(f, self.weight[:K].to(f.dtype))
        out = torch.zeros(N // 2 + 1, B, c, dtype=f.dtype)
        out[:K] = f
        return torch.fft.irfft(out, n=N, dim=0, norm="forward")
