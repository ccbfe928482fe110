"""MPD (Motion Planning Diffusion, IROS 2023) and MPD-Retrain, as in mpd-reference.md §2.4-5.4.

`mpd`          the reference model: state [q, q̇] over H = 64 waypoints, per-dimension min–max
               normalisation to [−1, 1], temporal U-Net (base 32, mults (1, 2, 4), kernel 5) conditioned
               on the sinusoidal time embedding only, 25-step DDPM with the exponential β schedule,
               ε-prediction, start/goal by inpainting. Tied to N = 64.
`mpd-retrain`  the same model trained from scratch at a target N on the dataset resampled to N
               (`fsdbench train mpd-retrain --env X --N 1024`); one checkpoint per N (tag `N<N>`),
               loaded lazily by `plan(..., N)`.

U-Net depth per N (`unet_mults`): the N = 64 model downsamples 64 → 32 → 16, so its coarsest level
has 16 points and its receptive field spans the whole horizon. A retrained model keeps that
coarsest length: levels L = max(3, 1 + ⌈log2(N/16)⌉), mults (1, 2, 4) followed by 4s (channels
capped at 128 so the parameter count grows by ~0.85M per extra level instead of doubling per level).
N must be divisible by 2^(L−1): N = 64 → (1, 2, 4) (MPD option 0, 997,124 parameters at state_dim 4);
N = 128 → (1, 2, 4, 4); N = 1024 → (1, 2, 4, 4, 4, 4, 4) (coarsest 16, N % 64 == 0). Other N are
refused with the nearest supported values.

Sampling (§5.4): x_T ~ N(0, I) with the hard conditions; DDPM ancestral steps t = 24 … 0 with x̂0
clamped to [−1, 1], the posterior mean, noise σ_post(t)·0.5 (none at t = 0), then 5 noise-free steps at
t = 0 (30 network evaluations). Guidance (§5.2-5.3, guide=True): at t < 7 and in the 5 extra steps,
5 guide steps on the posterior mean, each: unnormalise, gradient of every cost w.r.t. the
unnormalised state, per-waypoint L2 clip to 1.0, zero at the endpoints, times the cost's weight,
summed and subtracted in normalised space, hard conditions re-applied.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from fsdbench.device import rand, randint, randn
from fsdbench.diffusion.normalize import from_unit, to_unit
from fsdbench.errors import CorruptArtifact, UserError
from fsdbench.learned import (
    LearnedPlanner,
    collision_cost,
    load_model_file,
    model_dir,
    resolve_model_path,
    split_train_val,
    training_dataset,
    training_meta,
    with_profile_budget,
)
from fsdbench.planner import Problem

MPD_N = 64
N_DIFFUSION = 25
DURATION = 5.0  # trajectory duration (s), mpd-reference §5.1
#: the reference's training steps, the paper profile's (mpd-reference.md §4)
REFERENCE_STEPS = 500_000
SMOKE_RETRAIN_STEPS = 20


# ---- U-Net depth per resolution ------------------------------------------------------------------
def unet_levels(N: int) -> int:
    return max(3, 1 + math.ceil(math.log2(max(N, 1) / 16)))


def unet_mults(N: int) -> tuple[int, ...] | None:
    """Channel multipliers of the U-Net for horizon N, or None when N is not divisible by the
    depth's 2^(levels − 1)."""
    L = unet_levels(N)
    if N < 3 or N % (2 ** (L - 1)):
        return None
    return (1, 2, 4) + (4,) * (L - 3)


def _nearest_supported(N: int) -> list[int]:
    m = 2 ** (unet_levels(N) - 1)
    lo, hi = (N // m) * m, (N // m + 1) * m
    return [v for v in (lo, hi) if v >= 4 and unet_mults(v) is not None]


# ---- the model -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class MPDNetConfig:
    """The U-Net's sizes that `fsdbench train mpd --set KEY=VALUE` may change (the depth follows N)."""

    base: int = 32
    kernel: int = 5
    emb_dim: int = 32


class MPDDiffusion(nn.Module):
    """ε-prediction DDPM over normalised states [B, H, 2·dof] with a temporal U-Net.

    The normaliser (per-dimension dataset min / max of [q, q̇]) is stored as buffers `x_lo`, `x_hi`
    (so it travels in the state dict and the EMA copy)."""

    def __init__(self, dof: int, horizon: int, mults: tuple[int, ...] = (1, 2, 4), n_steps: int = N_DIFFUSION,
                 base: int = 32, kernel: int = 5, emb_dim: int = 32):
        super().__init__()
        from fsdbench.nn.unet import TemporalUNet

        mults = tuple(int(m) for m in mults)
        self.init_args = dict(dof=int(dof), horizon=int(horizon), mults=mults, n_steps=int(n_steps),
                              base=int(base), kernel=int(kernel), emb_dim=int(emb_dim))
        self.dof, self.horizon, self.state_dim, self.n_steps, self.emb_dim = dof, horizon, 2 * dof, n_steps, emb_dim
        if horizon % (2 ** (len(mults) - 1)):
            raise UserError(f"U-Net with mults {mults} needs N divisible by {2 ** (len(mults) - 1)}, got {horizon}")
        self.net = TemporalUNet(2 * dof, 2 * dof, cond_dim=emb_dim, base=base, mults=mults, kernel=kernel,
                                emb_dim=emb_dim)
        self.register_buffer("x_lo", torch.zeros(2 * dof))
        self.register_buffer("x_hi", torch.ones(2 * dof))
        # Schedule (not persistent: a function of n_steps). β_T = 1 exactly in float64 makes ᾱ_T = 0 and
        # 1/√ᾱ_T infinite; the reference's float32 round-off gives β_T ≈ 1 − 8.3e-7 and ᾱ_T ≈ 4.7e-8. We
        # clamp β at 1 − 1e-6 (ᾱ_T ≈ 5.7e-8); every other step is the exact exponential schedule.
        from fsdbench.diffusion.schedules import exponential_betas

        betas = exponential_betas(n_steps).clamp(max=1 - 1e-6)
        ab = torch.cumprod(1.0 - betas, 0)
        ab_prev = torch.cat([torch.ones(1, dtype=torch.float64), ab[:-1]])
        post_var = betas * (1 - ab_prev) / (1 - ab)
        sched = {
            "sqrt_ab": ab.sqrt(), "sqrt_1mab": (1 - ab).sqrt(),
            "sqrt_recip_ab": (1 / ab).sqrt(), "sqrt_recipm1_ab": (1 / ab - 1).sqrt(),
            "post_c0": betas * ab_prev.sqrt() / (1 - ab),
            "post_ct": (1 - ab_prev) * (1 - betas).sqrt() / (1 - ab),
            # log-variance clipped at t = 0 as in diffuser (σ_0 is never used: no noise at t = 0)
            "post_std": torch.exp(0.5 * torch.log(torch.cat([post_var[1:2], post_var[1:]]))),
        }
        for k, v in sched.items():
            self.register_buffer(k, v.float(), persistent=False)

    # normalisation -----------------------------------------------------------------------------
    def set_normalizer(self, lo, hi) -> None:
        lo = torch.as_tensor(lo, dtype=torch.float32)
        hi = torch.as_tensor(hi, dtype=torch.float32)
        hi = torch.maximum(hi, lo + 1e-6)
        self.x_lo.copy_(lo)
        self.x_hi.copy_(hi)

    def normalize(self, x):
        return to_unit(x, self.x_lo, self.x_hi)

    def unnormalize(self, x, clip: bool = True):
        return from_unit(x, self.x_lo, self.x_hi, clip)

    def conditions(self, q_s, q_g):
        """Normalised hard conditions [B, 2·dof] for start and goal (zero velocity)."""
        z = torch.zeros_like(q_s)
        return self.normalize(torch.cat([q_s, z], -1)), self.normalize(torch.cat([q_g, z], -1))

    @staticmethod
    def apply_conditions(x, c0, c1):
        x = x.clone()
        x[:, 0], x[:, -1] = c0, c1
        return x

    # network -----------------------------------------------------------------------------------
    def eps(self, x, t):
        from fsdbench.diffusion.schedules import timestep_embedding

        return self.net(x, None, timestep_embedding(t.long(), self.emb_dim))

    def loss(self, x0, generator=None, estimate: bool = False):
        """MSE(ε̂, ε) over the interior rows; x0 [B, H, 2·dof] normalised (rows 0 and H−1 hold the
        conditions and are inpainted in x_t). With `estimate`, also the X0Estimate: x̂₀ as the
        sampler forms it (clamped to the data range), endpoints the conditions, t = step / steps."""
        B = x0.shape[0]
        t = randint(0, self.n_steps, (B,), generator)
        noise = randn(x0.shape, generator)
        x_t = self.sqrt_ab[t][:, None, None] * x0 + self.sqrt_1mab[t][:, None, None] * noise
        x_t = self.apply_conditions(x_t, x0[:, 0], x0[:, -1])
        pred = self.eps(x_t, t)
        loss = ((pred - noise)[:, 1:-1] ** 2).mean()
        if not estimate:
            return loss
        from fsdbench.diffusion.training import X0Estimate

        x0_hat = (self.sqrt_recip_ab[t][:, None, None] * x_t - self.sqrt_recipm1_ab[t][:, None, None] * pred)
        x0_hat = self.apply_conditions(x0_hat.clamp(-1.0, 1.0), x0[:, 0], x0[:, -1])
        return loss, X0Estimate(t.float() / self.n_steps, lambda m: self.unnormalize(x0_hat[m])[..., :self.dof])

    # sampling ----------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(self, q_s, q_g, noise_std: float = 0.5, n_extra: int = 5, guide=None,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Unnormalised positions [B, H, dof] (endpoints exact). `guide`: an MPDGuide or None."""
        B, H, D = q_s.shape[0], self.horizon, self.state_dim
        c0, c1 = self.conditions(q_s.float(), q_g.float())
        x = self.apply_conditions(randn((B, H, D), generator), c0, c1)
        for t in list(range(self.n_steps - 1, -1, -1)) + [0] * n_extra:
            tt = torch.full((B,), t, dtype=torch.long)
            e = self.eps(x, tt)
            x0 = (self.sqrt_recip_ab[t] * x - self.sqrt_recipm1_ab[t] * e).clamp(-1.0, 1.0)
            mean = self.post_c0[t] * x0 + self.post_ct[t] * x
            if guide is not None and t < guide.t_start:
                mean = guide(self, mean, c0, c1)
            if t > 0:
                mean = mean + noise_std * self.post_std[t] * randn(mean.shape, generator)
            x = self.apply_conditions(mean, c0, c1)
        q = self.unnormalize(x)[..., :self.dof]
        q[:, 0], q[:, -1] = q_s, q_g
        return q


# ---- guidance ------------------------------------------------------------------------------------
def gp_smoothness_cost(x: torch.Tensor, dt: float, sigma: float = 1.0) -> torch.Tensor:
    """Σ_i e_iᵀ Q⁻¹ e_i per trajectory for states x [B, H, 2·dof], e_i = x_{i+1} − Φ x_i (constant
    velocity GP, Q_c = σ²·I; mpd-reference §5.2)."""
    d = x.shape[-1] // 2
    q, v = x[..., :d], x[..., d:]
    e_q = q[:, 1:] - q[:, :-1] - dt * v[:, :-1]
    e_v = v[:, 1:] - v[:, :-1]
    a, b, c = 12 / dt**3, -6 / dt**2, 4 / dt
    return (a * (e_q ** 2).sum(-1) + 2 * b * (e_q * e_v).sum(-1) + c * (e_v ** 2).sum(-1)).sum(-1) / sigma**2


class MPDGuide:
    """MPD's guide manager: collision (sum over waypoints of the sphere hinge, margin 0.05) and GP
    smoothness costs; per-cost per-waypoint L2-clipped gradients w.r.t. the unnormalised state."""

    def __init__(self, env, setting: str, horizon: int, w_collision: float = 1e-2, w_smooth: float = 1e-7,
                 margin: float = 0.05, n_guide_steps: int = 5, t_start: int = 7, max_grad_norm: float = 1.0,
                 duration: float = DURATION):
        self.env, self.setting = env, setting
        self.w_collision, self.w_smooth, self.margin = float(w_collision), float(w_smooth), float(margin)
        self.n_guide_steps, self.t_start, self.max_grad_norm = int(n_guide_steps), int(t_start), float(max_grad_norm)
        # the dataset's GPMP time step: the H support points span `duration`
        self.dt = duration / (horizon - 1)

    def costs(self):
        from fsdbench.geometry.validity import collision_cost

        dof = self.env.robot.dof
        out = []
        if self.w_collision:
            out.append((self.w_collision, lambda xu: collision_cost(self.env, self.setting, xu[..., :dof],
                                                                    margin=self.margin).sum(-1)))
        if self.w_smooth:
            out.append((self.w_smooth, lambda xu: gp_smoothness_cost(xu, self.dt)))
        return out

    def __call__(self, model: MPDDiffusion, x, c0, c1):
        terms = self.costs()
        for _ in range(self.n_guide_steps):
            with torch.enable_grad():
                xu = model.unnormalize(x).detach().requires_grad_(True)
                step = torch.zeros_like(x)
                for w, fn in terms:
                    (g,) = torch.autograd.grad(fn(xu).sum(), xu)
                    n = g.norm(dim=-1, keepdim=True)
                    g = g * (self.max_grad_norm / n.clamp_min(1e-12)).clamp(max=1.0)
                    g[:, 0] = 0.0
                    g[:, -1] = 0.0
                    step = step + w * g
            x = model.apply_conditions(x - step, c0, c1)
        return x


# ---- checkpoint loading --------------------------------------------------------------------------
def _horizon_hook(planner_cls, env, N: int):
    """Learning-curve hook at the model's own resolution (the core hook also asks for N = 1024)."""
    import time

    from fsdbench.evaluation import queries
    from fsdbench.evaluation.curves import VAL_QUERIES, VAL_SAMPLES, quick_valid_rate

    starts, goals = queries.load(env, "val", VAL_QUERIES)
    planner = planner_cls(env, N=N)

    def hook(step: int, model) -> dict:
        t = time.perf_counter()
        out = {f"val_valid_N{N}": quick_valid_rate(planner, env, model, starts, goals, N, VAL_SAMPLES),
               "eval_seconds": time.perf_counter() - t}
        model.train(False)
        return out

    return hook


# ---- planners ------------------------------------------------------------------------------------
class MPDPlanner(LearnedPlanner):
    name = "mpd"
    description = "MPD: DDPM over (q, q̇) at 64 waypoints, temporal U-Net, inpainted start/goal (N=64 only)"
    supported_N = (MPD_N,)
    #: guidance defaults (mpd-reference §5.2-5.4); override with options, e.g. w_collision=3e-2
    guide_defaults = dict(w_collision=1e-2, w_smooth=1e-7, margin=0.05, n_guide_steps=5, t_start=7,
                          max_grad_norm=1.0)
    noise_std = 0.5
    n_extra = 5
    settable_config = MPDNetConfig
    tuning_grid = {"lr": (3e-4, 1e-3), "base": (16, 32, 64)}

    def check_N(self, N: int) -> None:
        if N != MPD_N:
            raise UserError(f"planner 'mpd' is tied to its training grid N={MPD_N} and does not support N={N}; "
                            f"for N={N} use mpd-retrain (`fsdbench train mpd-retrain --env {self.env.name} "
                            f"--N {N}`, then `--method mpd-retrain`)")

    def load(self, N: int | None = None):
        model = super().load()
        if getattr(model, "horizon", None) != MPD_N:
            raise CorruptArtifact(f"checkpoint {self.checkpoint_path} holds a model for N="
                                  f"{getattr(model, 'horizon', '?')}, expected {MPD_N}")
        return model

    def model_for(self, N: int):
        m = self._model
        if m is not None and getattr(m, "horizon", None) == N:
            return m
        return self.load(N)

    guidance_keys = ("w_collision", "n_guide_steps")
    tuned_guidance = {"dense2d": {}, "simple2d": {"w_collision": 0.03}, "spheres3d": {}, "warehouse": {}}

    def guide_values(self) -> dict:
        return {**self.guide_defaults, **self.tuned_guidance_values(),
                **{k: self.options[k] for k in self.guide_defaults if k in self.options}}

    def make_guide(self, problem: Problem, N: int) -> MPDGuide:
        return MPDGuide(self.env, problem.setting, N, **self.guide_values())

    def sample(self, problem: Problem, n_samples: int, N: int, guide: bool = False):
        model = self.model_for(N)
        gen, q_s, q_g = self.sampling_inputs(problem, n_samples)
        g = self.make_guide(problem, N) if guide else None
        return model.sample(q_s, q_g, noise_std=float(self.options.get("noise_std", self.noise_std)),
                            n_extra=int(self.options.get("n_extra", self.n_extra)), guide=g, generator=gen)

    @classmethod
    def bench_model(cls, env, batch: int, N: int):
        """A freshly initialised model and a synthetic normalised batch (for `fsdbench bench`)."""
        g = torch.Generator().manual_seed(0)
        model = MPDDiffusion(env.robot.dof, N, unet_mults(N) or (1, 2, 4))
        return model, {"x0": rand((batch, N, 2 * env.robot.dof), g) * 2 - 1}

    # training ----------------------------------------------------------------------------------
    @classmethod
    def check_train_N(cls, env_name: str, N: int) -> None:
        if N != MPD_N:
            raise UserError(f"mpd is trained at N={MPD_N} only; for N={N} run "
                            f"`fsdbench train mpd-retrain --env {env_name} --N {N}`")

    @classmethod
    def train_config(cls, profile: str, N: int, steps, eval_every, seed, overrides: dict | None = None):
        from fsdbench.diffusion.training import TrainConfig

        # the environment's budget where it has one for the profile (cpu: `with_profile_budget`), the
        # reference's steps at the paper profile, unless --steps (docs/decisions.md: matched-budgets)
        if steps is None and profile == "paper":
            steps = REFERENCE_STEPS
        return TrainConfig.for_profile(profile, steps=steps, eval_every=eval_every, seed=seed, **(overrides or {}))

    @classmethod
    def training_steps(cls, env_name: str, profile: str, N: int = MPD_N) -> int:
        if profile == "paper":
            return cls.train_config(profile, N, None, None, None).steps
        return super().training_steps(env_name, profile, N)

    @classmethod
    def train(cls, env_name: str, profile: str = "cpu", steps: int | None = None, N: int = MPD_N,
              console=None, progress: bool = True, eval_every: int | None = None,
              dataset_profile: str | None = None, seed: int | None = None,
              contexts: int | None = None, train_overrides: dict | None = None, tag: str = "",
              **model_overrides):
        from fsdbench.data.resample import resample
        from fsdbench.diffusion.training import length_label, train
        from fsdbench.registry import get_env
        from fsdbench.runtime import torch_setup

        torch_setup()
        N = int(N)
        cls.check_train_N(env_name, N)
        env = get_env(env_name)
        mults = unet_mults(N)
        if mults is None:
            raise UserError(f"{cls.name} cannot train at N={N}: the U-Net for this N has {unet_levels(N)} levels "
                            f"and needs N divisible by {2 ** (unet_levels(N) - 1)}; nearest supported: "
                            f"{', '.join(map(str, _nearest_supported(N)))}")
        mults = tuple(model_overrides.pop("mults", mults))
        tcfg = cls.train_config(profile, N, steps, eval_every, seed,
                                with_profile_budget(env_name, profile, steps,
                                                    {**cls.train_defaults, **(train_overrides or {})}))
        data = training_dataset(env_name, dataset_profile or profile, contexts)
        # positions by the dataset's cubic interpolant; velocities (a function of time) resampled the same way
        pos = data.at_resolution(N)
        vel = resample(data.vels, N).astype(np.float32)
        vel[:, 0] = vel[:, -1] = 0.0
        x = torch.as_tensor(np.concatenate([pos, vel], axis=-1))
        model = MPDDiffusion(env.robot.dof, N, mults, **model_overrides)
        flat = x.reshape(-1, x.shape[-1])
        model.set_normalizer(flat.min(0).values, flat.max(0).values)  # full dataset, as the reference
        x0 = model.normalize(x).float()
        train_data, val_data = split_train_val({"x0": x0}, data.context, tcfg.seed)
        meta = training_meta(cls.name, env_name, data, N, profile, name=f"{cls.name} {env_name} N={N}")
        hook = _horizon_hook(cls, env, N) if tcfg.eval_every else None
        out_dir = model_dir(cls.name, env_name, tag or cls.tag_for({"N": N}))
        if console:
            console.print(f"{cls.name} on {env_name} at N={N}: {len(train_data['x0'])} train / "
                          f"{len(val_data['x0'])} val trajectories from {data.id}; U-Net mults {mults}, "
                          f"{sum(p.numel() for p in model.parameters()):,} parameters; {length_label(tcfg)}, "
                          f"batch {tcfg.batch_size} -> {out_dir}")
        return train(model, train_data, val_data, tcfg, out_dir, meta, console=console, progress=progress,
                     eval_hook=hook, collision_cost=collision_cost(env, tcfg))


class MPDCLPlanner(MPDPlanner):
    name = "mpd-cl"
    description = "Extension: MPD trained with the collision hinge on x̂₀ added to its loss (as fsdmp-cl)"
    table_block = "extension"
    train_defaults = {"collision_weight": 10.0}
    tuned_guidance = {"dense2d": {"n_guide_steps": 10}, "simple2d": {"n_guide_steps": 10}, "spheres3d": {},
                      "warehouse": {}}


class MPDRetrainPlanner(MPDPlanner):
    name = "mpd-retrain"
    description = "MPD retrained from scratch at the target N (one checkpoint per N; U-Net depth per N)"
    supported_N = None
    default_N = 1024
    takes_model_tag = False  # its model directories are tagged by N
    settable_config = None
    tuning_grid = {}
    model_per_N = True

    def __init__(self, env, checkpoint=None, **options):
        super().__init__(env, checkpoint, **options)
        self._explicit_checkpoint = checkpoint
        self._models: dict[int, tuple] = {}
        self._current_N = int(options["N"]) if "N" in options else None

    @classmethod
    def tag_for(cls, options: dict) -> str:
        return f"N{int(options.get('N', cls.default_N))}"

    @classmethod
    def train_command(cls, env_name: str, **options) -> str:
        return f"fsdbench train {cls.name} --env {env_name} --N {int(options.get('N', cls.default_N))}"

    def supports(self, N: int) -> bool:
        return N >= 3 and unet_mults(N) is not None

    def check_N(self, N: int) -> None:
        if not self.supports(N):
            near = _nearest_supported(N)
            raise UserError(f"planner 'mpd-retrain' does not support N={N}: its U-Net for this N has "
                            f"{unet_levels(N)} levels and needs N divisible by {2 ** (unet_levels(N) - 1)}"
                            + (f"; nearest supported: {', '.join(map(str, near))}" if near else ""))
        self._current_N = int(N)  # an argument-less load() (the CLI's warm-up) loads this resolution

    def load(self, N: int | None = None):
        if N is None:
            N = self._current_N if self._current_N is not None else self.default_N
        N = int(N)
        if N not in self._models:
            if self._explicit_checkpoint is not None and N == int(self.options.get("N", self.default_N)):
                path = self._explicit_checkpoint
            else:
                path = resolve_model_path(self.name, self.env.name, self.tag_for({"N": N}))
            cmd = self.train_command(self.env.name, N=N)
            model, ck = load_model_file(self, path, cmd, f" at N={N}")
            if getattr(model, "horizon", None) != N:
                raise CorruptArtifact(f"checkpoint {path} holds a model for N={getattr(model, 'horizon', '?')}, "
                                      f"expected N={N}")
            self._models[N] = (model, ck, path)
        self._model, self._ckpt, self.checkpoint_path = self._models[N]
        return self._model

    @classmethod
    def check_train_N(cls, env_name: str, N: int) -> None:
        pass

    @classmethod
    def train_config(cls, profile: str, N: int, steps, eval_every, seed, overrides: dict | None = None):
        from fsdbench.diffusion.training import TrainConfig

        extra = {}
        if profile == "cpu" and N > MPD_N:
            # the steps follow the environment's budget: a step at N = 1024 costs 23x one at N = 64
            # (326 against 14 GFLOP at batch 128; docs/decisions.md: matched-budgets)
            extra = dict(checkpoint_every=250, val_every=250)
        elif profile == "smoke" and N > MPD_N:
            # a step at N = 1024 costs ~40x one at N = 64: the smoke run proves the stage, in seconds
            extra = dict(steps=SMOKE_RETRAIN_STEPS, batch_size=8, checkpoint_every=10, val_every=10)
        elif profile == "paper":
            extra = dict(steps=REFERENCE_STEPS)
        if steps is not None:
            extra["steps"] = steps
        return TrainConfig.for_profile(profile, eval_every=eval_every, seed=seed, **extra, **(overrides or {}))
