"""Tests for fsdbench.spectral: DST-I conventions, zero-end projection, Matérn prior sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.fft
import torch

from fsdbench.errors import UserError
from fsdbench.spectral import (
    SpectralPrior,
    drift_eigs,
    dst_coeffs,
    dst_synth,
    from_zero_end,
    grid,
    matern_eigs,
    orthonormal_to_sine,
    sine_matrix,
    sine_to_orthonormal,
    synth_at,
    synthesis_with_line_matrix,
    zero_end,
    zero_end_analysis_with_ends_matrix,
)

F64 = torch.float64


def _smooth_a(t: torch.Tensor) -> torch.Tensor:
    """A smooth zero-end function that is not band-limited (b_k ~ k^-3)."""
    return t * (1 - t) * torch.sin(3 * t)


def _smooth_b(t: torch.Tensor) -> torch.Tensor:
    """A finite sine series plus a smooth non-band-limited zero-end term."""
    s = torch.sin
    return 0.7 * s(math.pi * t) + 0.2 * s(3 * math.pi * t) - 0.05 * s(10 * math.pi * t) + t * (1 - t) * torch.exp(t)


# ------------------------------------------------------------------------------ grid and matrix

def test_grid_endpoints_and_spacing():
    for N in (3, 64, 1024):
        t = grid(N, F64)
        assert t.shape == (N,)
        assert t[0].item() == 0.0 and t[-1].item() == 1.0
        assert torch.allclose(t.diff(), torch.full((N - 1,), 1.0 / (N - 1), dtype=F64))
    assert grid(5).dtype == torch.float32


@pytest.mark.parametrize("N", [2, 1, 0, -4])
def test_grid_too_small_raises(N):
    with pytest.raises(UserError, match="N must be an integer >= 3"):
        grid(N)
    with pytest.raises(UserError):
        dst_synth(torch.zeros(4, 1), N)


def test_dst_coeffs_too_small_raises():
    with pytest.raises(UserError):
        dst_coeffs(torch.zeros(2, 3), 1)


def test_sine_matrix_cached_and_values():
    S = sine_matrix(10, 4, F64)
    assert S.shape == (4, 8)
    assert sine_matrix(10, 4, F64) is S  # lru_cache hit
    t = grid(10, F64)[1:-1]
    k = torch.arange(1, 5, dtype=F64)[:, None]
    assert torch.allclose(S, torch.sin(k * math.pi * t), atol=1e-14)
    # Full square matrix: S S^T = ((N-1)/2) I.
    Sq = sine_matrix(10, 8, F64)
    assert torch.allclose(Sq @ Sq.T, 4.5 * torch.eye(8, dtype=F64), atol=1e-12)


@pytest.mark.parametrize("N", [3, 50, 64])
def test_folded_layer_matrices_give_coefficients_ends_and_line(N):
    """The spectral layer's two GEMM matrices: [Z; e₀ᵀ; e_{N−1}ᵀ] u = [dst_coeffs(u − line); u(0); u(1)]
    and [Sᵀ | 1−τ | τ] [b; u(0); u(1)] = dst_synth(b) + line(u)."""
    K = min(6, N - 2)
    tau = grid(N, F64)
    u = torch.randn(N, 5, dtype=F64)
    line = (1 - tau)[:, None] * u[:1] + tau[:, None] * u[-1:]
    z = zero_end_analysis_with_ends_matrix(N, K, F64) @ u
    torch.testing.assert_close(z[:K], dst_coeffs(u - line, K), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(z[K:], u[[0, -1]], rtol=0, atol=0)
    b = torch.randn(K, 5, dtype=F64)
    out = synthesis_with_line_matrix(N, K, F64) @ torch.cat([b, u[[0, -1]]])
    torch.testing.assert_close(out, dst_synth(b, N) + line, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------ scipy reference

@pytest.mark.parametrize("N", [3, 17, 64, 257])
def test_dst_coeffs_match_scipy_dst1(N):
    # Our interior has n = N-2 points and spacing 1/(N-1) = 1/(n+1). scipy's DST-I on n points is
    # y_{m-1} = 2 sum_{j=1}^{n} x_j sin(pi m j/(n+1)) = (N-1) b_m, so b = y[:K] / (N-1).
    rng = np.random.default_rng(0)
    x_int = rng.standard_normal((2, N - 2, 3))
    x = np.zeros((2, N, 3))
    x[:, 1:-1] = x_int
    y = scipy.fft.dst(x_int, type=1, axis=-2)
    for K in {1, max(1, (N - 2) // 2), N - 2}:
        b = dst_coeffs(torch.from_numpy(x), K)
        np.testing.assert_allclose(b.numpy(), y[:, :K] / (N - 1), rtol=0, atol=1e-12)
    # Synthesis is scipy's inverse DST-I applied to (N-1) b.
    b_full = dst_coeffs(torch.from_numpy(x), N - 2)
    x_rec = dst_synth(b_full, N).numpy()
    np.testing.assert_allclose(x_rec[:, 1:-1], scipy.fft.idst((N - 1) * b_full.numpy(), type=1, axis=-2), atol=1e-12)


def test_endpoints_ignored_by_analysis():
    x = torch.randn(3, 20, 2, dtype=F64)
    y = x.clone()
    y[:, 0] = 5.0
    y[:, -1] = -7.0
    assert torch.equal(dst_coeffs(x, 10), dst_coeffs(y, 10))


# ------------------------------------------------------------------------------ exactness

@pytest.mark.parametrize("N", [3, 5, 64, 300])
def test_analysis_synthesis_identity_full_K(N):
    x = torch.randn(4, N, 3, dtype=F64)
    x[:, 0] = 0
    x[:, -1] = 0
    b = dst_coeffs(x, N - 2)
    xr = dst_synth(b, N)
    assert torch.allclose(xr, x, atol=1e-12)
    assert torch.all(xr[:, 0] == 0) and torch.all(xr[:, -1] == 0)
    # and synthesis∘analysis on coefficients
    assert torch.allclose(dst_coeffs(dst_synth(b, N), N - 2), b, atol=1e-12)


def test_band_limited_recovered_at_any_resolution():
    b = torch.zeros(12, 1, dtype=F64)
    b[0], b[2], b[9] = 0.7, 0.2, -0.05
    for N in (16, 64, 1024, 2000):
        assert torch.allclose(dst_coeffs(dst_synth(b, N), 12), b, atol=1e-14)


def test_orthonormal_factor_and_parseval():
    # phi_k = sqrt(2) sin(k pi tau) has orthonormal coefficient e_k, sine coefficient sqrt(2) e_k.
    N, K = 129, 8
    t = grid(N, F64)
    phi3 = math.sqrt(2) * torch.sin(3 * math.pi * t)[:, None]
    b = dst_coeffs(phi3, K)[:, 0]
    e3 = torch.zeros(K, dtype=F64)
    e3[2] = 1.0
    assert torch.allclose(sine_to_orthonormal(b), e3, atol=1e-13)
    assert torch.allclose(orthonormal_to_sine(e3), b, atol=1e-13)
    # Parseval: ∫ x² = ½ Σ b_k² (trapezoid is exact for band-limited x with K ≤ N-2).
    bb = torch.randn(2, K, 3, dtype=F64)
    x = dst_synth(bb, N)
    integral = (x**2).sum(-2) / (N - 1)
    assert torch.allclose(integral, 0.5 * (bb**2).sum(-2), atol=1e-12)


@pytest.mark.parametrize("f", [_smooth_a, _smooth_b])
def test_resolution_invariant_leading_coefficients(f):
    # Tolerance: 1e-3 relative per coefficient for k <= 8 between N = 64 and N = 1024. The
    # trapezoid error at N = 64 is measured at <= 1.1e-4 relative (k = 8), so there is ~10x margin.
    K = 8
    for dtype in (F64, torch.float32):
        b64 = dst_coeffs(f(grid(64, F64))[:, None].to(dtype), K)[:, 0].double()
        b1k = dst_coeffs(f(grid(1024, F64))[:, None].to(dtype), K)[:, 0].double()
        rel = (b64 - b1k).abs() / b1k.abs()
        assert rel.max().item() < 1e-3, rel


# ------------------------------------------------------------------------------ synth_at

def test_synth_at_grid_equals_dst_synth_and_refines():
    b = torch.randn(3, 16, 2, dtype=F64)
    for N in (3, 50, 64):
        t = grid(N, F64)
        assert torch.allclose(synth_at(b, t), dst_synth(b, N), atol=1e-12)
    # float32 path
    b32 = b.float()
    assert torch.allclose(synth_at(b32, grid(64)), dst_synth(b32, 64), atol=1e-5)
    # arbitrary (non-uniform) tau, exact zero endpoints
    tau = torch.tensor([0.0, 0.013, 0.5, 0.77, 1.0], dtype=F64)
    x = synth_at(b, tau)
    k = torch.arange(1, 17, dtype=F64)
    ref = torch.einsum("pk,bkc->bpc", torch.sin(math.pi * tau[:, None] * k), b)
    assert torch.allclose(x, ref, atol=1e-12)
    assert torch.all(x[:, 0] == 0) and torch.all(x[:, -1] == 0)


# ------------------------------------------------------------------------------ zero-end

@pytest.mark.parametrize("N", [3, 50, 64, 1024, 2000])
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_zero_end_roundtrip_and_exact_endpoints(N, dtype):
    g = torch.Generator().manual_seed(N)
    B, C = 4, 7
    q_s = torch.randn(B, C, generator=g).to(dtype)
    q_g = torch.randn(B, C, generator=g).to(dtype)
    x = torch.randn(B, N, C, generator=g).to(dtype)
    x[:, 0] = q_s
    x[:, -1] = q_g
    xt = zero_end(x, q_s, q_g)
    assert torch.all(xt[:, 0] == 0) and torch.all(xt[:, -1] == 0)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(from_zero_end(xt, q_s, q_g), x, atol=tol)
    # A sampled zero-end function mapped back hits the endpoints exactly.
    b = torch.randn(B, 8, C, generator=g).to(dtype)
    y = from_zero_end(dst_synth(b, N), q_s, q_g, grid(N, dtype))
    assert torch.equal(y[:, 0], q_s) and torch.equal(y[:, -1], q_g)


def test_zero_end_bad_tau_raises():
    with pytest.raises(UserError):
        zero_end(torch.zeros(1, 5, 2), torch.zeros(1, 2), torch.zeros(1, 2), grid(6))


# ------------------------------------------------------------------------------ spectra

def test_matern_eigs_values_and_errors():
    c = matern_eigs(32, sigma=1.0, kappa=1.0, alpha=1.0)
    assert c.shape == (32,)
    assert math.isclose(c[0].item(), 1 / (math.pi**2 + 1), rel_tol=1e-12)  # 9.2e-2 in notes §3.2
    assert math.isclose(c[31].item(), 1 / (32**2 * math.pi**2 + 1), rel_tol=1e-12)
    cn = matern_eigs(32, sigma=5.0, kappa=3.0, alpha=2.0, normalize=True)
    assert math.isclose(cn[0].item(), 1.0, rel_tol=1e-12)
    assert torch.allclose(cn, matern_eigs(32, 1.0, 3.0, 2.0) / matern_eigs(32, 1.0, 3.0, 2.0)[0])
    for bad in (0.5, 0.3, 0.0, -1.0):
        with pytest.raises(UserError, match="not trace-class"):
            matern_eigs(8, alpha=bad)
        with pytest.raises(UserError, match="not trace-class"):
            SpectralPrior(K=8, alpha=bad)
    SpectralPrior(K=8, alpha=0.3, white=True)  # white-noise ablation is allowed
    with pytest.raises(UserError):
        matern_eigs(8, sigma=0.0, alpha=1.0)


def test_drift_eigs():
    assert torch.equal(drift_eigs(8), torch.ones(8, dtype=F64))
    lam = drift_eigs(8, "power", gamma=1.0, kappa=2.0)
    k = torch.arange(1, 9, dtype=F64)
    assert torch.allclose(lam, (k**2 * math.pi**2 + 4) / (math.pi**2 + 4))
    assert lam[0].item() == pytest.approx(1.0)
    with pytest.raises(UserError):
        drift_eigs(8, "exotic")


def test_alpha_k_schedule():
    p = SpectralPrior(K=6, kappa=1.0, alpha=1.5)
    ab = torch.tensor([[0.9, 0.5], [0.1, 1.0]])
    a = p.alpha_k(ab)
    assert a.shape == (2, 2, 6)
    assert torch.allclose(a, ab[..., None].expand(2, 2, 6))
    pp = SpectralPrior(K=6, kappa=1.0, alpha=1.5, drift="power", gamma=0.5)
    ap = pp.alpha_k(ab)
    assert torch.allclose(ap, ab[..., None] ** pp.drift_eigs().float())
    assert torch.all(ap[0, 0].diff() < 0)  # higher modes are noised earlier
    assert pp.alpha_k(torch.tensor(1e-9), clamp_min=1e-4).min().item() == pytest.approx(1e-4)


# ------------------------------------------------------------------------------ sampling

@pytest.mark.parametrize("drift,gamma", [("constant", 0.0), ("power", 1.0)])
@pytest.mark.parametrize("white", [False, True])
def test_sampled_variances_match_prior(drift, gamma, white):
    # 20000 samples x 2 channels = 40000 draws per mode: the relative standard error of a variance
    # estimate is sqrt(2/40000) = 0.71%; tolerance 5% (~7 standard errors) with a fixed seed.
    K, C, B = 16, 2, 20000
    p = SpectralPrior(K=K, sigma=1.0, kappa=3.0, alpha=1.5, drift=drift, gamma=gamma, white=white)
    target = p.variances()  # orthonormal basis: c_k / lambda_k
    assert torch.allclose(p.sine_variances(), 2 * target)
    g = torch.Generator().manual_seed(1234)
    b = p.sample_xi_coeffs((B, K, C), generator=g, dtype=F64)
    emp_sine = b.pow(2).mean(dim=(0, 2))
    assert torch.allclose(emp_sine / (2 * target), torch.ones(K, dtype=F64), atol=0.05)
    emp_ortho = sine_to_orthonormal(b).pow(2).mean(dim=(0, 2))
    assert torch.allclose(emp_ortho / target, torch.ones(K, dtype=F64), atol=0.05)
    # Grid samples: recovered coefficients (K <= N-2) have the same variances, and the pointwise
    # variance is Var x(tau) = sum_k 2 (c_k/lambda_k) sin^2(k pi tau).
    N = 64
    g = torch.Generator().manual_seed(99)
    x = p.sample_xi(B, N, C, generator=g, dtype=F64)
    assert x.shape == (B, N, C)
    assert torch.all(x[:, 0] == 0) and torch.all(x[:, -1] == 0)
    emp = dst_coeffs(x, K).pow(2).mean(dim=(0, 2))
    assert torch.allclose(emp / (2 * target), torch.ones(K, dtype=F64), atol=0.05)
    S = sine_matrix(N, K, F64)
    var_x = (2 * target[:, None] * S**2).sum(0)
    emp_x = x[:, 1:-1].pow(2).mean(dim=(0, 2))
    assert torch.allclose(emp_x / var_x, torch.ones(N - 2, dtype=F64), atol=0.05)


def test_sample_xi_same_function_across_resolutions():
    # The same generator state gives the same function at every N: N = 1009 (1008 = 16 * 63
    # intervals) contains the N = 64 grid as every 16th point.
    p = SpectralPrior(K=16, kappa=3.0, alpha=2.0)
    x64 = p.sample_xi(3, 64, 2, generator=torch.Generator().manual_seed(5), dtype=F64)
    x_fine = p.sample_xi(3, 1009, 2, generator=torch.Generator().manual_seed(5), dtype=F64)
    assert torch.allclose(x_fine[:, ::16], x64, atol=1e-12)
    b = p.sample_xi_coeffs((3, 16, 2), generator=torch.Generator().manual_seed(5), dtype=F64)
    assert torch.allclose(synth_at(b, grid(1024, F64)), dst_synth(b, 1024), atol=1e-12)


def test_sample_xi_coeffs_shape_check():
    p = SpectralPrior(K=8)
    with pytest.raises(UserError):
        p.sample_xi_coeffs((4, 7, 2))


# ------------------------------------------------------------------------------ preconditioning

def test_precondition_conventions_agree():
    # Linear functional J(b) = ∫ h(τ) x(τ) dτ with x = Σ b_k sin(kπτ) (trapezoid on the grid).
    # The L² gradient function is h, with sine coefficients d = dst_coeffs(h); autograd gives
    # ∂J/∂b = d/2 exactly. Both conventions must give the same step in b.
    p = SpectralPrior(K=12, kappa=2.0, alpha=1.5, drift="power", gamma=0.5)
    N = 200
    t = grid(N, F64)
    h = (torch.cos(5 * t) * t * (1 - t) + t**2 * (1 - t))[None, :, None].repeat(2, 1, 3)
    b = torch.randn(2, 12, 3, dtype=F64, requires_grad=True)
    J = (h * dst_synth(b, N)).sum() / (N - 1)
    (grad_b,) = torch.autograd.grad(J, b)
    d = dst_coeffs(h, 12)
    assert torch.allclose(grad_b, d / 2, atol=1e-12)
    step_fn = p.precondition(-d, wrt="function")
    step_cf = p.precondition(-grad_b, wrt="coeffs")
    assert torch.allclose(step_fn, step_cf, atol=1e-12)
    assert torch.allclose(step_fn, -d * p.variances()[:, None])
    with pytest.raises(UserError):
        p.precondition(d, wrt="grid")
