"""MPD-Spline: diffusion over B-spline control points (MPD-Splines, T-RO 2025; mpd-splines-reference.md).

Representation (§2): a clamped degree-5 B-spline with n control points on phase τ ∈ [0, 1]; 22 desired
control points (30 for spheres3d). Six are fixed by the query, cp[0] = cp[1] = cp[2] = q_s and
cp[−3] = cp[−2] = cp[−1] = q_g (start/goal position, zero velocity and zero acceleration), and removed
from the learned vector. The learnable count (desired − 6) is rounded *up* to a multiple of 8 as in the
reference, which adds control points to the spline (18 desired → 16 learnable → 22 in the spline); 22
and 30 give 16 and 24 learnable points, already multiples of 8.
Training targets: least-squares control points of each dataset trajectory (`bspline.fit_learnable`,
uniform phase by waypoint index), normalised per dimension to [−1, 1] by their dataset min / max.

Model (§3): temporal U-Net over the learnable control points (base 32, mults (1, 2, 4) for the point
mass, (1, 2, 4, 8) for the Panda) conditioned on the sinusoidal time embedding concatenated with a
context MLP on the normalised [q_s, q_g] (1 layer of width 32 in 2D; 2 layers of width 128 for the
Panda); cosine schedule with 100 discrete steps, ε-prediction, trained with the shared loop.

Sampling (§5.2): DDIM, 15 steps with the quadratic skip, η = 0.5, x̂0 clamped to [−1, 1]; with guidance,
the last 30 % of the steps (20 % in warehouse) do 4 guide iterations each: the guide gradient of the
cost w.r.t. the normalised control points of the *noisy* x_t (through the basis), clipped by value at
1.0, is mixed into the noise prediction ε̃ = 0.25·ε̂ + lr·clip(∇J) (lr = 1.0), the DDIM update is redone
from the current x and the displacement from the step's start is clamped to ±0.15.
Cost J (§5.4): duration·∫₀¹ [10·collision(q(s)) + 1·joint-limit hinge (eps 0.03) + 0.01·½‖q'(s)‖
+ 0.001·½‖q''(s)‖] ds, a trapezoid over 128 phase points (num_T_pts), independent of the output N.
An output at resolution N is the spline evaluated at N uniform phase points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from fsdbench.device import rand, randint, randn
from fsdbench.diffusion.normalize import from_unit, to_unit
from fsdbench.learned import (
    LearnedPlanner,
    collision_cost,
    curve_hook,
    model_dir,
    split_train_val,
    training_dataset,
    training_meta,
    with_profile_budget,
)
from fsdbench.planner import Problem
from planners.mpd_spline.bspline import BSpline, fit_learnable, full_control_points, learnable_count

ESTIMATE_N = 64  # waypoints of x̂₀'s trajectory in the training loop's collision term (the datasets')

DEGREE = 5
N_DIFFUSION = 100
DEFAULT_CONTROL_POINTS = {"spheres3d": 30}  # others: 22 (mpd-splines-reference §2.2)


def default_control_points(env_name: str) -> int:
    return DEFAULT_CONTROL_POINTS.get(env_name, 22)


def ddim_timesteps(total: int, steps: int, skip: str = "quadratic") -> list[tuple[int, int]]:
    """(t, t_next) pairs of the reference's `ddim_create_time_pairs`, ending with (1, 0).

    Duplicates from the integer rounding are filled with the smallest missing times (the reference
    draws them at random, unseeded)."""
    if skip == "quadratic":
        seq = np.linspace(0, np.sqrt(total * 0.9), steps) ** 2
    elif skip == "uniform":
        seq = np.linspace(0, total - 1, steps)
    else:
        raise ValueError(f"unknown skip type {skip}")
    times = np.unique(seq.astype(int))
    if len(times) < steps:
        missing = np.setdiff1d(np.arange(total), times)[: steps - len(times)]
        times = np.sort(np.concatenate([times, missing]))
    times = [-1] + times.tolist()
    times = list(reversed(times))
    pairs = list(zip(times[:-1], times[1:], strict=True))
    return [(1, 0) if tn < 0 else (t, tn) for t, tn in pairs]


#: the reference's training steps per robot, the paper profile's (mpd-splines-reference.md §3)
REFERENCE_STEPS = {"pointmass": 2_000_000, "panda": 3_000_000}


@dataclass(frozen=True)
class MPDSplineNetConfig:
    """The network's sizes that `fsdbench train mpd-spline --set KEY=VALUE` may change; unset, each
    keeps its per-robot default (`MPDSplinePlanner.architecture`, `default_control_points`)."""

    base: int = 32
    kernel: int = 5
    emb_dim: int = 32
    ctx_layers: int = 1
    ctx_width: int = 32
    n_control_points: int = 22


class MPDSplineDiffusion(nn.Module):
    def __init__(self, dof: int, n_learn: int, mults: tuple[int, ...] = (1, 2, 4), ctx_layers: int = 1,
                 ctx_width: int = 32, n_steps: int = N_DIFFUSION, degree: int = DEGREE, base: int = 32,
                 kernel: int = 5, emb_dim: int = 32):
        super().__init__()
        from fsdbench.nn.unet import TemporalUNet

        mults = tuple(int(m) for m in mults)
        self.init_args = dict(dof=int(dof), n_learn=int(n_learn), mults=mults, ctx_layers=int(ctx_layers),
                              ctx_width=int(ctx_width), n_steps=int(n_steps), degree=int(degree), base=int(base),
                              kernel=int(kernel), emb_dim=int(emb_dim))
        self.dof, self.n_learn, self.n_steps, self.emb_dim = dof, n_learn, n_steps, emb_dim
        self.spline = BSpline(n_learn + 6, degree)
        layers, width = [], 2 * dof
        for _ in range(ctx_layers):
            layers += [nn.Linear(width, ctx_width), nn.Mish()]
            width = ctx_width
        self.context = nn.Sequential(*layers)
        self.net = TemporalUNet(dof, dof, cond_dim=emb_dim + ctx_width, base=base, mults=mults, kernel=kernel,
                                emb_dim=emb_dim)
        self.register_buffer("cp_lo", torch.zeros(dof))
        self.register_buffer("cp_hi", torch.ones(dof))
        self.register_buffer("q_lo", torch.zeros(dof))
        self.register_buffer("q_hi", torch.ones(dof))
        from fsdbench.diffusion.schedules import discrete_cosine_alpha_bar

        self.register_buffer("alpha_bar", discrete_cosine_alpha_bar(n_steps).float(), persistent=False)

    # normalisation -----------------------------------------------------------------------------
    def set_normalizer(self, cp_lo, cp_hi, q_lo, q_hi) -> None:
        f32 = lambda v: torch.as_tensor(np.asarray(v), dtype=torch.float32)  # noqa: E731
        for lo_buf, hi_buf, lo, hi in ((self.cp_lo, self.cp_hi, cp_lo, cp_hi), (self.q_lo, self.q_hi, q_lo, q_hi)):
            lo_buf.copy_(f32(lo))
            hi_buf.copy_(torch.maximum(f32(hi), f32(lo) + 1e-6))

    def norm_cp(self, cp):
        return to_unit(cp, self.cp_lo, self.cp_hi)

    def unnorm_cp(self, x, clip: bool = True):
        return from_unit(x, self.cp_lo, self.cp_hi, clip)

    def context_input(self, q_s, q_g):
        return torch.cat([to_unit(q_s, self.q_lo, self.q_hi), to_unit(q_g, self.q_lo, self.q_hi)], dim=-1)

    # network -----------------------------------------------------------------------------------
    def eps(self, x, t, ctx_emb):
        from fsdbench.diffusion.schedules import timestep_embedding

        cond = torch.cat([timestep_embedding(t.long(), self.emb_dim), ctx_emb], dim=-1)
        return self.net(x, None, cond)

    def loss(self, cp0, ctx, generator=None, estimate: bool = False):
        """MSE(ε̂, ε) on normalised learnable control points; with `estimate`, also the X0Estimate:
        the trajectory of x̂₀'s control points at the training grid of 64 waypoints, t = step / steps."""
        B = cp0.shape[0]
        t = randint(0, self.n_steps, (B,), generator)
        noise = randn(cp0.shape, generator)
        ab = self.alpha_bar[t][:, None, None]
        x_t = ab.sqrt() * cp0 + (1 - ab).sqrt() * noise
        pred = self.eps(x_t, t, self.context(ctx))
        loss = ((pred - noise) ** 2).mean()
        if not estimate:
            return loss
        from fsdbench.diffusion.training import X0Estimate

        x0_hat = (x_t - (1 - ab).sqrt() * pred) / ab.sqrt()
        q_s = from_unit(ctx[:, :self.dof], self.q_lo, self.q_hi, False)
        q_g = from_unit(ctx[:, self.dof:], self.q_lo, self.q_hi, False)
        return loss, X0Estimate(t.float() / self.n_steps,
                                lambda m: self.to_trajectory(x0_hat[m], q_s[m], q_g[m], ESTIMATE_N))

    # trajectories ------------------------------------------------------------------------------
    def control_points(self, x, q_s, q_g, clip: bool = True):
        return full_control_points(self.unnorm_cp(x, clip), q_s, q_g)

    def basis(self, N: int, order: int = 0) -> tuple[torch.Tensor, ...]:
        """(B, B', …, B^(order)) at N uniform phase points as float32 tensors (cached per N)."""
        key = (int(N), int(order))
        cache = self.__dict__.setdefault("_basis_cache", {})
        if key not in cache:
            if len(cache) > 32:
                cache.clear()
            cache[key] = tuple(torch.tensor(b, dtype=torch.float32)
                               for b in self.spline.grid_basis_derivatives(N, order))
        return cache[key]

    def to_trajectory(self, x, q_s, q_g, N: int):
        B = self.basis(N)[0].to(x.dtype)
        q = B @ self.control_points(x, q_s, q_g)
        q[:, 0], q[:, -1] = q_s, q_g
        return q

    @staticmethod
    def _ddim_update(x, e, a, a_next, c):
        """x_next = √ᾱ_next·x̂0 + c·ε with x̂0 = (x − √(1−ᾱ)·ε)/√ᾱ clamped to [−1, 1]."""
        x0 = ((x - (1 - a).sqrt() * e) / a.sqrt()).clamp(-1.0, 1.0)
        return x0 * a_next.sqrt() + c * e

    @torch.no_grad()
    def sample(self, q_s, q_g, N: int, steps: int = 15, eta: float = 0.5, skip: str = "quadratic",
               guide=None, generator: torch.Generator | None = None) -> torch.Tensor:
        Bn = q_s.shape[0]
        ctx_emb = self.context(self.context_input(q_s, q_g))
        x = randn((Bn, self.n_learn, self.dof), generator)
        pairs = ddim_timesteps(self.n_steps, steps, skip)
        guided_from = len(pairs) - guide.n_active(len(pairs)) if guide is not None else len(pairs) + 1
        for k, (t, tn) in enumerate(pairs):
            tt = torch.full((Bn,), t, dtype=torch.long)
            a, an = self.alpha_bar[t], self.alpha_bar[tn]
            sigma = eta * ((1 - a / an) * (1 - an) / (1 - a)).clamp_min(0).sqrt()
            c = (1 - an - sigma ** 2).clamp_min(0).sqrt()
            e = self.eps(x, tt, ctx_emb)
            if guide is not None and k >= guided_from:
                x_start = x.clone()
                for _ in range(guide.n_guide_steps):
                    g = guide.grad(self, x, q_s, q_g).clamp(-guide.clip_value, guide.clip_value)
                    x_new = self._ddim_update(x, e * guide.scale_prior + guide.lr * g, a, an, c)
                    x = x_start + (x_new - x_start).clamp(-guide.max_perturb, guide.max_perturb)
            else:
                x = self._ddim_update(x, e, a, an, c)
            if tn >= 1 and eta > 0:
                x = x + sigma * randn(x.shape, generator)
        return self.to_trajectory(x, q_s, q_g, N)


class SplineGuide:
    """The MPD-Splines cost guide over a fixed phase grid (gradient w.r.t. normalised control points)."""

    def __init__(self, env, setting: str, w_collision: float = 10.0, w_limits: float = 1.0, w_vel: float = 0.01,
                 w_acc: float = 0.001, margin: float = 0.02, limits_eps: float = 0.03, n_eval: int = 128,
                 duration: float = 10.0, lr: float = 1.0, scale_prior: float = 0.25, max_perturb: float = 0.15,
                 clip_value: float = 1.0, n_guide_steps: int = 4, start_fraction: float = 0.3):
        self.env, self.setting = env, setting
        self.w_collision, self.w_limits, self.w_vel, self.w_acc = w_collision, w_limits, w_vel, w_acc
        self.margin, self.limits_eps, self.n_eval, self.duration = margin, limits_eps, int(n_eval), duration
        self.lr, self.scale_prior, self.max_perturb, self.clip_value = lr, scale_prior, max_perturb, clip_value
        self.n_guide_steps, self.start_fraction = int(n_guide_steps), float(start_fraction)

    def n_active(self, n_steps: int) -> int:
        return math.ceil(self.start_fraction * n_steps)

    def cost(self, model: MPDSplineDiffusion, x, q_s, q_g):
        from fsdbench.geometry.validity import collision_cost, joint_limit_excess

        B0, B1, B2 = (b.to(x.dtype) for b in model.basis(self.n_eval, 2))
        cp = model.control_points(x, q_s, q_g, clip=False)
        q = B0 @ cp
        per_point = 0.0
        if self.w_collision:
            per_point = per_point + self.w_collision * collision_cost(self.env, self.setting, q, margin=self.margin)
        if self.w_limits:
            below, above = joint_limit_excess(self.env.robot, q, self.limits_eps)
            lim = 0.5 * (below.norm(dim=-1) + above.norm(dim=-1))
            per_point = per_point + self.w_limits * lim
        if self.w_vel:
            per_point = per_point + self.w_vel * 0.5 * (B1 @ cp).norm(dim=-1)
        if self.w_acc:
            per_point = per_point + self.w_acc * 0.5 * (B2 @ cp).norm(dim=-1)
        s = torch.linspace(0.0, 1.0, self.n_eval, dtype=x.dtype)
        return self.duration * torch.trapezoid(per_point, s, dim=-1)

    def grad(self, model, x, q_s, q_g):
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            (g,) = torch.autograd.grad(self.cost(model, xg, q_s, q_g).sum(), xg)
        return g


class MPDSplinePlanner(LearnedPlanner):
    name = "mpd-spline"
    description = "MPD-Spline: DDIM over degree-5 B-spline control points (continuous; evaluated at any N)"
    supported_N = None
    ddim_steps, eta = 15, 0.5
    settable_config = MPDSplineNetConfig
    tuning_grid = {"lr": (3e-4, 1e-3), "base": (16, 32, 64)}

    def guide_defaults(self) -> dict:
        panda = self.env.robot_name == "panda"
        return dict(w_collision=10.0, w_limits=1.0, w_vel=0.01, w_acc=0.001, margin=0.05 if panda else 0.02,
                    limits_eps=0.03, n_eval=128, duration=10.0, lr=1.0, scale_prior=0.25, max_perturb=0.15,
                    clip_value=1.0, n_guide_steps=4, start_fraction=0.2 if self.env.name == "warehouse" else 0.3)

    guidance_keys = ("w_collision", "n_guide_steps")
    tuned_guidance = {"dense2d": {"w_collision": 10 / 3, "n_guide_steps": 8}, "simple2d": {"n_guide_steps": 8},
                      "spheres3d": {"w_collision": 30.0, "n_guide_steps": 8},
                      "warehouse": {"w_collision": 30.0, "n_guide_steps": 8}}

    def guide_values(self) -> dict:
        d = self.guide_defaults()
        return {**d, **self.tuned_guidance_values(), **{k: self.options[k] for k in d if k in self.options}}

    def make_guide(self, problem: Problem) -> SplineGuide:
        return SplineGuide(self.env, problem.setting, **self.guide_values())

    def sample(self, problem: Problem, n_samples: int, N: int, guide: bool = False):
        model = self.load()
        gen, q_s, q_g = self.sampling_inputs(problem, n_samples)
        return model.sample(q_s, q_g, N, steps=int(self.options.get("steps", self.ddim_steps)),
                            eta=float(self.options.get("eta", self.eta)),
                            guide=self.make_guide(problem) if guide else None, generator=gen)

    @staticmethod
    def architecture(env) -> dict:
        """Per-robot network size (mpd-splines-reference: a deeper U-Net and context MLP for the Panda)."""
        panda = env.robot_name == "panda"
        return dict(mults=(1, 2, 4, 8) if panda else (1, 2, 4), ctx_layers=2 if panda else 1,
                    ctx_width=128 if panda else 32)

    @classmethod
    def bench_model(cls, env, batch: int, N: int):
        """A freshly initialised model and a synthetic normalised batch (for `fsdbench bench`; the
        network sees control points, so N does not change the step)."""
        g = torch.Generator().manual_seed(0)
        n_learn = learnable_count(default_control_points(env.name))
        model = MPDSplineDiffusion(env.robot.dof, n_learn, **cls.architecture(env))
        return model, {"cp0": rand((batch, n_learn, env.robot.dof), g) * 2 - 1,
                       "ctx": rand((batch, 2 * env.robot.dof), g) * 2 - 1}

    @classmethod
    def training_steps(cls, env_name: str, profile: str, N: int = 64) -> int:
        """The reference's 2M (point mass) or 3M (Panda) steps at the paper profile
        (mpd-splines-reference.md §3), the profile's elsewhere."""
        from fsdbench.registry import get_env

        if profile == "paper":
            return REFERENCE_STEPS[get_env(env_name).robot_name]
        return super().training_steps(env_name, profile, N)

    @classmethod
    def train(cls, env_name: str, profile: str = "cpu", steps: int | None = None, N: int = 64,
              console=None, progress: bool = True, eval_every: int | None = None,
              dataset_profile: str | None = None, seed: int | None = None,
              contexts: int | None = None, train_overrides: dict | None = None, tag: str = "",
              **model_overrides):
        from fsdbench.diffusion.training import TrainConfig, length_label, train
        from fsdbench.registry import get_env
        from fsdbench.runtime import torch_setup

        torch_setup()
        env = get_env(env_name)
        desired = int(model_overrides.pop("n_control_points", default_control_points(env_name)))
        n_learn = learnable_count(desired)
        arch = {**cls.architecture(env), **model_overrides}
        # the environment's budget (cpu), the reference's steps (paper), unless --steps
        # (docs/decisions.md: matched-budgets)
        if steps is None and profile == "paper":
            steps = cls.training_steps(env_name, profile)
        tcfg = TrainConfig.for_profile(profile, steps=steps, eval_every=eval_every, seed=seed,
                                       **with_profile_budget(env_name, profile, steps,
                                                             {**cls.train_defaults, **(train_overrides or {})}))
        data = training_dataset(env_name, dataset_profile or profile, contexts)
        trajs = data.at_resolution(int(N)).astype(np.float64)  # N = 64: the stored trajectories
        model = MPDSplineDiffusion(env.robot.dof, n_learn, **arch)
        learn, fitted = fit_learnable(model.spline, trajs, data.start, data.goal)
        fit_rms = float(np.sqrt(np.mean((fitted - trajs) ** 2)))
        fit_max = float(np.abs(fitted - trajs).max())
        flat_cp = learn.reshape(-1, env.robot.dof)
        flat_q = trajs.reshape(-1, env.robot.dof)
        model.set_normalizer(flat_cp.min(0), flat_cp.max(0), flat_q.min(0), flat_q.max(0))
        cp0 = model.norm_cp(torch.as_tensor(learn, dtype=torch.float32))
        ctx = model.context_input(torch.as_tensor(data.start, dtype=torch.float32),
                                  torch.as_tensor(data.goal, dtype=torch.float32))
        train_data, val_data = split_train_val({"cp0": cp0, "ctx": ctx}, data.context, tcfg.seed)
        meta = training_meta(cls.name, env_name, data, int(N), profile, control_points=n_learn + 6, desired_control_points=desired, fit_rms=fit_rms, fit_max_abs=fit_max)
        hook = curve_hook(cls, env, tcfg)
        out_dir = model_dir(cls.name, env_name, tag)
        if console:
            console.print(f"{cls.name} on {env_name}: {n_learn + 6} control points ({n_learn} learnable, degree "
                          f"{DEGREE}); least-squares fit RMS {fit_rms:.2e} (max {fit_max:.2e}) on {len(trajs)} "
                          f"trajectories; {len(train_data['cp0'])} train / {len(val_data['cp0'])} val; "
                          f"{sum(p.numel() for p in model.parameters()):,} parameters; {length_label(tcfg)} -> {out_dir}")
        return train(model, train_data, val_data, tcfg, out_dir, meta, console=console, progress=progress,
                     eval_hook=hook, collision_cost=collision_cost(env, tcfg))


class MPDSplineCLPlanner(MPDSplinePlanner):
    name = "mpd-spline-cl"
    description = "Extension: MPD-Spline trained with the collision hinge on x̂₀ added to its loss (as fsdmp-cl)"
    train_defaults = {"collision_weight": 10.0}
    tuned_guidance = {"dense2d": {"w_collision": 10 / 3, "n_guide_steps": 8}, "simple2d": {}, "spheres3d": {},
                      "warehouse": {"n_guide_steps": 8}}
