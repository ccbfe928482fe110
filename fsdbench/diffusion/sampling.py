"""Mode-wise DDIM for function-space diffusion (paper Algorithm 2), with C-preconditioned guidance."""

from __future__ import annotations

import torch

from fsdbench.diffusion.guidance import GuideConfig, TrajectoryCost
from fsdbench.diffusion.schedules import cosine_alpha_bar


def _guide(model, b0, q_s, q_g, N: int, cost: TrajectoryCost, cfg: GuideConfig, steps: int):
    """Move the clean estimate b0 down the cost gradient, preconditioned by F⁻¹C, clipped per sample.
    The cost is evaluated on `cfg.cost_grid(N)` waypoints (b0 is resolution-free). A sample whose
    gradient is zero does not move, so it would get the same zero gradient at every later step of
    this call: it leaves the batch, and the steps cost only the samples still moving
    (docs/decisions.md: guide-active-set)."""
    G = cfg.cost_grid(N)
    # on an accelerator the batch runs in parallel, and a data-dependent batch would cost a host
    # sync per step: the batch shrinks on the CPU only (the samples are the same either way)
    shrink = b0.device.type == "cpu"
    b0 = b0.detach().clone()
    active = torch.arange(b0.shape[0], device=b0.device)
    for _ in range(steps):
        with torch.enable_grad():
            b = b0[active].requires_grad_(True)
            J = cost(model.to_trajectory(b, q_s[active], q_g[active], G)).sum()
            (g,) = torch.autograd.grad(J, b)
        b = b.detach()
        if shrink:
            moving = (g != 0).flatten(1).any(dim=1)  # a NaN gradient keeps its sample, as the whole-batch loop would
            active, g, b = active[moving], g[moving], b[moving]
            if not len(active):
                break
        step = model.prior.precondition(-g, wrt="coeffs")
        norm = step.flatten(1).norm(dim=1).clamp_min(1e-12)
        step = step * (cfg.clip / norm).clamp(max=1.0)[:, None, None]
        b0[active] = b + cfg.weight * step
    return b0


@torch.no_grad()
def ddim_sample(model, q_s: torch.Tensor, q_g: torch.Tensor, N: int, steps: int = 25, eta: float = 0.0,
                cost: TrajectoryCost | None = None, guide: GuideConfig | None = None,
                generator: torch.Generator | None = None, rho: float = 1.0,
                start: tuple[torch.Tensor, int] | None = None, noise_scale: float = 1.0,
                clamp_x0: bool = False) -> torch.Tensor:
    """Samples [B, N, dof] for conditions q_s, q_g [B, dof]; endpoints exact.

    Step t → s (per mode k): b_s = √α_k(s) b̂₀ + √(1−α_k(s)) (√(1−η²) ξ̂ + η z), z ~ N(0, F⁻¹C).
    η = 0 is deterministic DDIM; η = 1 (the planners' default) discards ξ̂ and re-noises b̂₀ to the
    level of s, which corrects the model's errors of earlier steps instead of carrying them along
    (the planners' sampler defaults: docs/decisions.md: fsdmp-sampler).
    With guidance, b̂₀ takes `inner_steps` preconditioned gradient steps before the update when
    t is in the last `start_fraction` of the chain, and `extra_steps` more at the end.
    The times are t_i = (1 − i/steps)^rho: rho > 1 spends more of the steps at low noise, where the
    fine detail (clearance to obstacles) is decided, and makes the last evaluated t small.
    `start` = (clean normalised coefficients b₀ [B, K, C], step i) begins the chain at step i from
    b₀ noised to t_i instead of from pure noise (SDEdit; `fsdbench diagnose` uses it to find where
    along the chain samples lose validity).
    `noise_scale` multiplies z (a sampling temperature; 1 samples the learned distribution, 0 makes the
    chain deterministic, every sample the same path).
    `clamp_x0` keeps every b̂₀ inside the training data's per-joint range (`clamp_to_data`), as MPD
    clamps x̂₀ to [−1, 1] of its min–max normalisation.
    """
    B, C = q_s.shape
    K = model.cfg.modes
    b = model.prior.sample_xi_coeffs((B, K, C), generator=generator)
    ts = torch.linspace(1.0, 0.0, steps + 1) ** rho
    first = 0
    if start is not None:
        clean, first = start
        a = model.prior.alpha_k(cosine_alpha_bar(ts[first]))[..., None]
        b = a.sqrt() * clean + (1 - a).sqrt() * b
    guided_from = int(round(steps * (1 - guide.start_fraction))) if guide else steps + 1
    b0 = b
    for i in range(first, steps):
        t, s = ts[i], ts[i + 1]
        b0, xi = model.predict(b, t.expand(B), q_s, q_g, N)
        if clamp_x0:
            b0 = model.clamp_to_data(b0, q_s, q_g)
        if cost is not None and guide is not None and i >= guided_from:
            b0 = _guide(model, b0, q_s, q_g, N, cost, guide, guide.inner_steps)
        if i == steps - 1:
            break
        a_s = model.prior.alpha_k(cosine_alpha_bar(s))[..., None]
        noise = (eta * noise_scale) * model.prior.sample_xi_coeffs(b.shape, generator=generator) if eta > 0 else 0.0
        b = a_s.sqrt() * b0 + (1 - a_s).sqrt() * ((1 - eta ** 2) ** 0.5 * xi + noise)
    if cost is not None and guide is not None and guide.extra_steps:
        b0 = _guide(model, b0, q_s, q_g, N, cost, guide, guide.extra_steps)
    return model.to_trajectory(b0, q_s, q_g, N)
