"""Sine-basis (DST-I) spectral tools for FSD-MP: grid, transforms, zero-end projection, Matérn prior.

Conventions (see shared/reference/function-space-notes.md §2, §3, §5, §6):

* **Grid.** ``N`` counts waypoints *including both endpoints*: τ_j = j/(N−1), j = 0..N−1, so there
  are N−2 interior points and M = N−1 intervals of width 1/M.
* **Layout.** Function values are ``[..., N, C]`` (time second-to-last, channels last); sine
  coefficients are ``[..., K, C]`` (mode k = 1..K second-to-last, channels last).
* **Sine basis b (what the transforms use).** x(τ) = Σ_k b_k sin(kπτ), with the resolution-invariant
  normalisation b_k ≈ 2∫₀¹ x(τ) sin(kπτ) dτ (trapezoid: b = (2/M) S x_interior). The same b
  describes the same function at every N.
* **Orthonormal basis X (what the paper's theory uses).** φ_k = √2 sin(kπτ) and X^k = ⟨x, φ_k⟩, so
  **b_k = √2 X^k** and Var(b_k) = 2 Var(X^k). Parseval: ∫₀¹ x² dτ = Σ (X^k)² = ½ Σ b_k².
* **Prior.** ξ ~ N(0, F⁻¹C): Var(X^k) = c_k/λ_k, Var(b_k) = 2 c_k/λ_k, with Matérn c_k and drift λ_k.
* **Preconditioning.** F⁻¹C is diagonal in either basis, so applied to the sine coefficients of a
  *function* it multiplies mode k by c_k/λ_k; applied to an autograd gradient ∂J/∂b it gives the
  step 2 (c_k/λ_k) ∂J/∂b_k in b (see :meth:`SpectralPrior.precondition`).

The transforms are two small matmuls against cached sine matrices (not an FFT): for K ≤ 64 this is
faster on CPU, exact, differentiable, and the synthesis works at arbitrary τ (notes §2.3).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import torch

from fsdbench.device import randn
from fsdbench.errors import UserError

__all__ = [
    "grid",
    "sine_matrix",
    "dst_coeffs",
    "dst_synth",
    "synth_at",
    "zero_end",
    "from_zero_end",
    "sine_to_orthonormal",
    "orthonormal_to_sine",
    "matern_eigs",
    "drift_eigs",
    "SpectralPrior",
]

SQRT2 = math.sqrt(2.0)


def _constant(fn):
    """Tell torch.compile that `fn`'s result is a constant of its (hashable) arguments: a compiled
    model then embeds the cached matrix instead of tracing its construction into every call.
    (On the plain getter, not the lru_cache wrapper, which torch.compile looks through.)"""
    return torch.compiler.assume_constant_result(fn)


# --------------------------------------------------------------------------------------------
# Grid and cached sine matrices
# --------------------------------------------------------------------------------------------

def _check_n(N: int) -> int:
    if isinstance(N, bool) or int(N) != N or N < 3:
        raise UserError(
            f"grid size N must be an integer >= 3 (N counts waypoints including both endpoints), got {N!r}"
        )
    return int(N)


def _check_k(K: int) -> int:
    if isinstance(K, bool) or int(K) != K or K < 1:
        raise UserError(f"number of sine modes K must be an integer >= 1, got {K!r}")
    return int(K)


def _dev(device: torch.device | str | None) -> torch.device:
    return torch.get_default_device() if device is None else torch.device(device)


def grid(N: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> torch.Tensor:
    """Uniform grid τ_j = j/(N−1), j = 0..N−1 (both endpoints included; τ_0 = 0, τ_{N−1} = 1 exactly)."""
    N = _check_n(N)
    return (torch.arange(N, dtype=torch.float64, device="cpu") / (N - 1)).to(dtype=dtype, device=_dev(device))


@lru_cache(maxsize=128)
def _sine_full64(N: int, K: int) -> torch.Tensor:
    """S[k−1, j] = sin(kπ j/(N−1)) for k = 1..K, j = 0..N−1, float64, endpoint columns exactly 0.

    The argument is reduced exactly in integers (kj mod 2M) so large N·K stays accurate, and the
    entries with kj ≡ 0 (mod M) are set to exact zeros.
    """
    M = N - 1
    k = torch.arange(1, K + 1, dtype=torch.int64, device="cpu")[:, None]
    j = torch.arange(N, dtype=torch.int64, device="cpu")[None, :]
    r = (k * j) % (2 * M)
    S = torch.sin(math.pi * r.to(torch.float64) / M)
    return torch.where(r % M == 0, torch.zeros((), dtype=torch.float64, device="cpu"), S)


@lru_cache(maxsize=128)
def _sine_matrix_cached(N: int, K: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return _sine_full64(N, K)[:, 1:-1].contiguous().to(dtype=dtype, device=device)


@lru_cache(maxsize=128)
def _analysis_matrix_cached(N: int, K: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """[K, N] = (2/(N−1)) S over the full grid; the endpoint columns are exactly 0 (endpoints ignored)."""
    return (_sine_full64(N, K) * (2.0 / (N - 1))).to(dtype=dtype, device=device)


@lru_cache(maxsize=128)
def _synthesis_matrix_cached(N: int, K: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """[N, K] = Sᵀ over the full grid; the endpoint rows are exactly 0 (synthesised endpoints are 0)."""
    return _sine_full64(N, K).T.contiguous().to(dtype=dtype, device=device)


@_constant
def _analysis_matrix(N: int, K: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return _analysis_matrix_cached(N, K, dtype, device)


@_constant
def _synthesis_matrix(N: int, K: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    return _synthesis_matrix_cached(N, K, dtype, device)


@lru_cache(maxsize=128)
def _zero_end_analysis_cached(N: int, K: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    A = _sine_full64(N, K) * (2.0 / (N - 1))
    tau = grid(N, torch.float64, "cpu")
    A[:, 0] -= A @ (1 - tau)  # column 0 of A is 0, so this is exactly −A(1−τ)
    A[:, -1] -= A @ tau
    return A.to(dtype=dtype, device=device)


@lru_cache(maxsize=128)
def _zero_end_analysis_with_ends_cached(N: int, K: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    ends = torch.zeros(2, N, dtype=torch.float64, device="cpu")
    ends[0, 0] = ends[1, -1] = 1.0
    return torch.cat([_zero_end_analysis_cached(N, K, torch.float64, torch.device("cpu")), ends]).to(
        dtype=dtype, device=device)


@_constant
def zero_end_analysis_with_ends_matrix(N: int, K: int, dtype: torch.dtype = torch.float32,
                                       device: torch.device | str | None = None) -> torch.Tensor:
    """[K+2, N] matrix [Z; e₀ᵀ; e_{N−1}ᵀ]: Z u = dst_coeffs(u − line(u), K) (the analysis of the zero-end
    projection folded into one matrix), then two rows that pick out u(0) and u(1), the inputs of
    :func:`synthesis_with_line_matrix` (cached; do not modify)."""
    return _zero_end_analysis_with_ends_cached(_check_n(N), _check_k(K), dtype, _dev(device))


@lru_cache(maxsize=128)
def _synthesis_with_line_cached(N: int, K: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    tau = grid(N, torch.float64, "cpu")
    return torch.cat([_sine_full64(N, K).T, (1 - tau)[:, None], tau[:, None]], dim=1).to(dtype=dtype, device=device)


@_constant
def synthesis_with_line_matrix(N: int, K: int, dtype: torch.dtype = torch.float32,
                               device: torch.device | str | None = None) -> torch.Tensor:
    """[N, K+2] matrix [Sᵀ | 1−τ | τ]: applied to [b; u(0); u(1)] it gives dst_synth(b) plus the
    endpoint line of u, so a spectral layer's synthesis and line are one GEMM (cached; do not modify)."""
    return _synthesis_with_line_cached(_check_n(N), _check_k(K), dtype, _dev(device))


@_constant
def sine_matrix(
    N: int, K: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> torch.Tensor:
    """Truncated sine matrix S[k−1, j−1] = sin(kπτ_j), k = 1..K, over the interior j = 1..N−2: [K, N−2].

    Cached per (N, K, dtype, device) with ``functools.lru_cache``; the returned tensor is shared, so
    do not modify it in place. Analysis is b = (2/(N−1)) S x_interior, synthesis x_interior = Sᵀ b;
    for K = N−2 the square matrix satisfies S Sᵀ = ((N−1)/2) I, so the pair is exact.
    """
    return _sine_matrix_cached(_check_n(N), _check_k(K), dtype, _dev(device))


sine_matrix.cache_info = _sine_matrix_cached.cache_info  # type: ignore[attr-defined]
sine_matrix.cache_clear = _sine_matrix_cached.cache_clear  # type: ignore[attr-defined]


# --------------------------------------------------------------------------------------------
# Transforms
# --------------------------------------------------------------------------------------------

def dst_coeffs(x: torch.Tensor, K: int) -> torch.Tensor:
    """Analysis: zero-end values x [..., N, C] (endpoints included) → sine coefficients b [..., K, C].

    b_k = (2/(N−1)) Σ_{j=1}^{N−2} x_j sin(kπτ_j), the trapezoid rule for 2∫₀¹ x(τ) sin(kπτ) dτ.
    The endpoint rows of x are ignored (assumed 0; apply :func:`zero_end` first). Equivalent to
    ``scipy.fft.dst(x_interior, type=1, axis=-2)[:K] / (N−1)``. Modes k > N−2 alias on the grid.
    """
    if x.dim() < 2:
        raise UserError(f"dst_coeffs expects x of shape [..., N, C], got shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise UserError(f"dst_coeffs expects a floating-point tensor, got {x.dtype}")
    N = _check_n(x.shape[-2])
    A = _analysis_matrix(N, _check_k(K), x.dtype, x.device)
    return torch.matmul(A, x)


def dst_synth(b: torch.Tensor, N: int) -> torch.Tensor:
    """Synthesis: sine coefficients b [..., K, C] → values x(τ_j) = Σ_k b_k sin(kπτ_j) [..., N, C].

    The grid is :func:`grid` (N); the endpoint rows are exactly 0. Inverse of :func:`dst_coeffs` on
    the interior when K = N−2 (and on band-limited functions with K ≤ N−2).
    """
    if b.dim() < 2:
        raise UserError(f"dst_synth expects b of shape [..., K, C], got shape {tuple(b.shape)}")
    if not b.is_floating_point():
        raise UserError(f"dst_synth expects a floating-point tensor, got {b.dtype}")
    St = _synthesis_matrix(_check_n(N), _check_k(b.shape[-2]), b.dtype, b.device)
    return torch.matmul(St, b)


def synth_at(b: torch.Tensor, tau: torch.Tensor | Sequence[float]) -> torch.Tensor:
    """Evaluate x(τ) = Σ_k b_k sin(kπτ) at arbitrary τ: b [..., K, C], τ [P] (or [..., P]) → [..., P, C].

    τ need not be uniform or in [0, 1]. Values at τ = 0 and τ = 1 are exactly 0. The sines are
    computed in float64 and cast to b's dtype; differentiable in b (and in τ).
    """
    if b.dim() < 2:
        raise UserError(f"synth_at expects b of shape [..., K, C], got shape {tuple(b.shape)}")
    if not torch.is_tensor(tau):
        tau = torch.tensor(tau, dtype=torch.float64)
    tau = tau.to(device=b.device)
    if tau.dim() < 1:
        tau = tau.reshape(1)
    K = _check_k(b.shape[-2])
    k = torch.arange(1, K + 1, dtype=torch.float64, device=b.device)
    t64 = tau.to(torch.float64)
    S = torch.sin(math.pi * t64[..., :, None] * k)  # [..., P, K]
    edge = ((t64 == 0) | (t64 == 1))[..., :, None]
    S = torch.where(edge, torch.zeros((), dtype=torch.float64, device=b.device), S)
    return torch.matmul(S.to(b.dtype), b)


def sine_to_orthonormal(b: torch.Tensor) -> torch.Tensor:
    """Sine-basis coefficients b_k → orthonormal-basis coefficients X^k = ⟨x, √2 sin(kπ·)⟩ = b_k/√2."""
    return b / SQRT2


def orthonormal_to_sine(X: torch.Tensor) -> torch.Tensor:
    """Orthonormal-basis coefficients X^k → sine-basis coefficients b_k = √2 X^k."""
    return X * SQRT2


# --------------------------------------------------------------------------------------------
# Zero-end projection
# --------------------------------------------------------------------------------------------

def _line(q_s: torch.Tensor, q_g: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    w = tau[:, None]  # [N, 1]
    return (1 - w) * q_s[..., None, :] + w * q_g[..., None, :]


def _tau_for(x: torch.Tensor, tau: torch.Tensor | None) -> torch.Tensor:
    if tau is None:
        return grid(x.shape[-2], dtype=x.dtype, device=x.device)
    tau = torch.as_tensor(tau, dtype=x.dtype, device=x.device)
    if tau.dim() != 1 or tau.shape[0] != x.shape[-2]:
        raise UserError(f"tau must have shape [{x.shape[-2]}] to match x {tuple(x.shape)}, got {tuple(tau.shape)}")
    return tau


def zero_end(
    x: torch.Tensor, q_s: torch.Tensor, q_g: torch.Tensor, tau: torch.Tensor | None = None
) -> torch.Tensor:
    """Zero-end projection x̃(τ) = x(τ) − (1−τ) q_s − τ q_g.

    x [..., N, C]; q_s, q_g [..., C] (broadcastable); tau [N], default :func:`grid` (N). If
    x(0) = q_s and x(1) = q_g then x̃ has exactly zero endpoints (the weights at τ = 0, 1 are exact).
    For a DST-FNO feature u, ``zero_end(u, u[..., 0, :], u[..., -1, :])`` removes its endpoint line.
    """
    return x - _line(q_s, q_g, _tau_for(x, tau))


def from_zero_end(
    x_tilde: torch.Tensor, q_s: torch.Tensor, q_g: torch.Tensor, tau: torch.Tensor | None = None
) -> torch.Tensor:
    """Inverse of :func:`zero_end`: x(τ) = x̃(τ) + (1−τ) q_s + τ q_g.

    With x̃ from :func:`dst_synth` (exactly zero endpoints) the result has x(0) = q_s and x(1) = q_g
    exactly.
    """
    return x_tilde + _line(q_s, q_g, _tau_for(x_tilde, tau))


# --------------------------------------------------------------------------------------------
# Spectra
# --------------------------------------------------------------------------------------------

def _modes64(K: int) -> torch.Tensor:
    return torch.arange(1, _check_k(K) + 1, dtype=torch.float64, device="cpu")


def matern_eigs(
    K: int,
    sigma: float = 1.0,
    kappa: float = 1.0,
    alpha: float = 1.0,
    normalize: bool = False,
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """Eigenvalues of C = σ²(−Δ_D + κ²)^(−α) on [0, 1]: c_k = σ² (k²π² + κ²)^(−α), k = 1..K → [K].

    These are the variances of the *orthonormal*-basis coefficients (φ_k = √2 sin kπτ). With
    ``normalize=True`` σ² is chosen so that c_1 = 1, i.e. c_k = ((π²+κ²)/(k²π²+κ²))^α, and ``sigma``
    is not used. Raises UserError unless α > 1/2 (trace class), σ > 0 and κ ≥ 0.
    """
    if not math.isfinite(alpha) or alpha <= 0.5:
        raise UserError(
            f"Matérn exponent alpha={alpha} gives a covariance that is not trace-class on [0, 1] "
            "(need alpha > 0.5); use the white-noise ablation explicitly if that is intended"
        )
    if not math.isfinite(sigma) or sigma <= 0:
        raise UserError(f"Matérn sigma must be > 0, got {sigma}")
    if not math.isfinite(kappa) or kappa < 0:
        raise UserError(f"Matérn kappa must be >= 0, got {kappa}")
    k = _modes64(K)
    lap = k**2 * math.pi**2 + kappa**2
    if normalize:
        c = ((math.pi**2 + kappa**2) / lap) ** alpha
    else:
        c = sigma**2 * lap ** (-alpha)
    return c.to(dtype)


def drift_eigs(
    K: int,
    kind: str = "constant",
    gamma: float = 0.0,
    kappa: float = 1.0,
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """Drift eigenvalues λ_k, k = 1..K → [K].

    ``kind='constant'``: λ_k = 1 (standard VP with coloured noise; one schedule for all modes).
    ``kind='power'``: λ_k = ((k²π² + κ²)/(π² + κ²))^γ (λ_1 = 1; high modes diffuse faster for γ > 0).
    """
    k = _modes64(K)
    if kind == "constant":
        lam = torch.ones_like(k)
    elif kind == "power":
        if not math.isfinite(gamma):
            raise UserError(f"drift gamma must be finite, got {gamma}")
        if not math.isfinite(kappa) or kappa < 0:
            raise UserError(f"drift kappa must be >= 0, got {kappa}")
        lam = ((k**2 * math.pi**2 + kappa**2) / (math.pi**2 + kappa**2)) ** gamma
    else:
        raise UserError(f"unknown drift kind {kind!r}; expected 'constant' or 'power'")
    return lam.to(dtype)


@dataclass(frozen=True)
class SpectralPrior:
    """Mode-wise forward-process spectrum: Matérn (or white) noise C and drift F, diagonal in sin(kπτ).

    ``white=True`` is the "White Noise" ablation: c_k = 1 for every retained mode (not trace-class in
    the limit, allowed here because only K modes are kept; α is then not checked or used). The drift
    uses the same κ as the noise for ``drift='power'``.
    """

    K: int
    sigma: float = 1.0
    kappa: float = 1.0
    alpha: float = 1.0
    drift: str = "constant"
    gamma: float = 0.0
    normalize: bool = True
    white: bool = False

    def __post_init__(self) -> None:
        _check_k(self.K)
        self.noise_eigs()  # validate parameters early
        self.drift_eigs()

    # -- spectra (float64 on CPU; cast at use) --------------------------------------------------
    def noise_eigs(self) -> torch.Tensor:
        """c_k, k = 1..K (orthonormal-basis covariance eigenvalues) [K], float64."""
        if self.white:
            return torch.ones(self.K, dtype=torch.float64, device="cpu")
        return matern_eigs(self.K, self.sigma, self.kappa, self.alpha, normalize=self.normalize)

    def drift_eigs(self) -> torch.Tensor:
        """λ_k, k = 1..K [K], float64."""
        return drift_eigs(self.K, self.drift, self.gamma, self.kappa)

    def variances(self) -> torch.Tensor:
        """Per-mode variance of ξ ~ N(0, F⁻¹C) in the ORTHONORMAL basis: Var(ξ^k) = c_k/λ_k [K], float64.

        In the sine basis b the variance is twice this (:meth:`sine_variances`).
        """
        return self.noise_eigs() / self.drift_eigs()

    def sine_variances(self) -> torch.Tensor:
        """Per-mode variance of ξ's sine-basis coefficients b_k = √2 ξ^k: 2 c_k/λ_k [K], float64."""
        return 2.0 * self.variances()

    # -- schedule -------------------------------------------------------------------------------
    def alpha_k(self, alpha_bar_t: torch.Tensor, clamp_min: float | None = None) -> torch.Tensor:
        """Per-mode schedule α_k(t) = ᾱ(t)^{λ_k}: ᾱ [...] → [..., K] (dtype/device of ᾱ).

        ``clamp_min`` optionally floors α_k (e.g. 1e-4, notes §5) to bound 1/√α_k in x̂₀.
        To broadcast against coefficients [..., K, C] use ``alpha_k(a)[..., None]``.
        """
        a = torch.as_tensor(alpha_bar_t)
        if not a.is_floating_point():
            a = a.to(torch.float32)
        lam = self.drift_eigs().to(dtype=a.dtype, device=a.device)
        out = a[..., None] ** lam
        if clamp_min is not None:
            out = out.clamp_min(clamp_min)
        return out

    # -- sampling -------------------------------------------------------------------------------
    def sample_xi_coeffs(
        self,
        shape: Sequence[int],
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> torch.Tensor:
        """Sine-basis coefficients b of ξ ~ N(0, F⁻¹C), truncated to K modes: tensor of ``shape``.

        ``shape`` is the full coefficient shape [..., K, C] (modes second-to-last, must equal K).
        b_k = √2 ξ^k with ξ^k = √(c_k/λ_k) ε^k, ε ~ N(0, 1), so Var(b_k) = 2 c_k/λ_k. ε is drawn
        on the generator's device (the CPU) and moved to ``device`` (default: the current device), so
        a seed gives the same noise on every device.
        """
        shape = tuple(int(s) for s in shape)
        if len(shape) < 2 or shape[-2] != self.K:
            raise UserError(f"sample_xi_coeffs expects shape [..., K={self.K}, C], got {shape}")
        eps = randn(shape, generator, dtype=dtype, device=_dev(device))
        std = self.sine_variances().sqrt().to(dtype=dtype, device=eps.device)
        return eps * std[:, None]

    def sample_xi(
        self,
        batch: int,
        N: int,
        C: int,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> torch.Tensor:
        """Function values of ξ ~ N(0, F⁻¹C) (K modes) on :func:`grid` (N): [batch, N, C], zero endpoints.

        Equal to ``dst_synth(sample_xi_coeffs((batch, K, C), generator), N)``; the same generator
        state gives the same function at every N.
        """
        b = self.sample_xi_coeffs((batch, self.K, C), generator=generator, dtype=dtype, device=device)
        return dst_synth(b, N)

    # -- guidance -------------------------------------------------------------------------------
    def precondition(self, g_coeffs: torch.Tensor, wrt: str = "function") -> torch.Tensor:
        """Apply F⁻¹C to a gradient given in sine-basis coefficients [..., K, C] → step in b [..., K, C].

        ``wrt='function'`` (default): ``g_coeffs`` are the sine coefficients d of an L² gradient
        *function* g(τ) = Σ d_k sin(kπτ) (e.g. ``dst_coeffs`` of −∇_x J(τ) as a density). F⁻¹C is
        diagonal in the basis, so the result is the sine coefficients of F⁻¹C g: (c_k/λ_k) d_k.

        ``wrt='coeffs'``: ``g_coeffs`` are an autograd gradient w.r.t. the sine coefficients,
        −∂J/∂b_k. Since ∂J/∂ξ^k = √2 ∂J/∂b_k and Δb_k = √2 Δξ^k, the orthonormal step
        Δξ^k = (c_k/λ_k)(−∂J/∂ξ^k) is Δb_k = 2 (c_k/λ_k)(−∂J/∂b_k). Both forms give the same step.
        """
        if g_coeffs.dim() < 2 or g_coeffs.shape[-2] != self.K:
            raise UserError(f"precondition expects [..., K={self.K}, C], got {tuple(g_coeffs.shape)}")
        if wrt == "function":
            scale = self.variances()
        elif wrt == "coeffs":
            scale = self.sine_variances()
        else:
            raise UserError(f"precondition: wrt must be 'function' or 'coeffs', got {wrt!r}")
        return g_coeffs * scale.to(dtype=g_coeffs.dtype, device=g_coeffs.device)[:, None]
