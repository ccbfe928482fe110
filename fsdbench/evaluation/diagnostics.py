"""Where a function-space diffusion model loses validity (`fsdbench diagnose`).

Two measurements on paths of the model's own training contexts (never the evaluation queries):
- **chain from data**: noise training paths to t_i and run the rest of the sampler's chain; the
  valid rate against the starting step says which part of the chain (coarse route choice at high
  noise, fine clearance at low noise) turns expert paths into invalid ones;
- **denoising error**: the largest position error along the path of one x̂₀ estimate, against that
  of the noisy input itself, per t; an x̂₀ worse than its input marks a precision floor.
"""

from __future__ import annotations

import numpy as np


def training_paths(planner, count: int, seed: int = 0):
    """`count` trajectories of the planner's training contexts (the validation contexts excluded), as
    float32 tensors (x [count, 64, dof], q_s, q_g)."""
    import torch

    data, held_out = planner.training_split()
    rows = np.random.default_rng(seed).choice(np.where(~held_out)[0], min(count, int((~held_out).sum())),
                                              replace=False)
    return tuple(torch.as_tensor(a[rows], dtype=torch.float32) for a in (data.trajs, data.start, data.goal))


def chain_from_data(planner, x, q_s, q_g, start_steps: list[int], steps: int, eta: float, seed: int = 0):
    """Valid rate of the chain begun at each step index of `start_steps` from the paths x."""
    import torch

    from fsdbench.diffusion.sampling import ddim_sample
    from fsdbench.geometry.validity import ValidityChecker

    model = planner.load()
    clean = model.to_coeffs(x, q_s, q_g)
    checker = ValidityChecker(planner.env, "train")
    rows = []
    for i in start_steps:
        out = ddim_sample(model, q_s, q_g, x.shape[1], steps=steps, eta=eta, start=(clean, i),
                          generator=torch.Generator().manual_seed(seed))
        t = 1.0 - i / steps
        rows.append({"start_step": i, "t": t, "valid": float(checker.check(out).valid.mean())})
    return rows


def denoising_error(planner, x, q_s, q_g, times: list[float], seed: int = 0):
    """Median (over paths) of the largest waypoint error of x̂₀ and of the noisy input, per t."""
    import torch

    from fsdbench.diffusion.schedules import cosine_alpha_bar

    model = planner.load()
    clean = model.to_coeffs(x, q_s, q_g)
    g = torch.Generator().manual_seed(seed)
    N = x.shape[1]
    rows = []
    with torch.no_grad():
        for t in times:
            tt = torch.full((len(x),), float(t))
            a = model.prior.alpha_k(cosine_alpha_bar(tt))[..., None]
            b_t = a.sqrt() * clean + (1 - a).sqrt() * model.prior.sample_xi_coeffs(clean.shape, generator=g)
            x0, _ = model.predict(b_t, tt, q_s, q_g, N)

            def err(b):
                return (model.to_trajectory(b, q_s, q_g, N) - x).norm(dim=-1).amax(dim=1).median()

            rows.append({"t": float(t), "x0_error": float(err(x0)), "input_error": float(err(b_t / a.sqrt()))})
    return rows
