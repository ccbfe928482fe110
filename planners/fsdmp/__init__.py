"""FSD-MP: function-space diffusion with a DST-FNO (the paper's method), and its ablation variants.

The variants differ from FSD-MP in exactly one swapped part:
  fsdmp-fno    periodic FFT spectral layers instead of DST layers
  fsdmp-white  identity (white) noise covariance instead of Matérn
  fsdmp-unet   a temporal U-Net backbone instead of the DST-FNO
"""

from __future__ import annotations

from dataclasses import asdict, replace

import numpy as np

from fsdbench.diffusion.function_space import FSDConfig
from fsdbench.diffusion.guidance import GuideConfig
from fsdbench.learned import (
    LearnedPlanner,
    curve_hook,
    extra_data_tag,
    model_dir,
    split_contexts,
    split_train_val,
    training_dataset,
    training_meta,
)
from fsdbench.planner import Problem


class FSDMPPlanner(LearnedPlanner):
    name = "fsdmp"
    description = "FSD-MP: function-space diffusion, DST-FNO, trained at N=64, sampled at any N"
    model_overrides: dict = {}
    settable_config = FSDConfig
    #: sampling defaults (chosen on validation queries; README "FSD-MP defaults")
    ddim_steps = 25
    # η = 1 re-noises from x̂₀ at every step (fsdbench.diffusion.sampling). On the 15k-step simple2d
    # model (val queries 20 x 20): η = 0 34 %, η = 0.5 32 %, η = 1 46 % (25 steps) / 53 % (50 steps);
    # the textbook DDPM variance instead gave 35 % / 38 %
    eta = 1.0
    # time spacing t_i = (1 − i/M)^rho (fsdbench.diffusion.sampling). Val queries 20 x 20, N=64,
    # rho = 1 / 2 / 3: simple2d 2,000-context model 64.0 / 71.3 / 67.0 %, 500-context model 62.3 /
    # 61.0 %; dense2d 23.8 / 25.8 / 27.8 %; warehouse (10 x 20) 69.0 / 70.0 / 70.5 %; spheres3d
    # 7.5 / 5.0 %. No consistent gain beyond the ±5-point noise of these sets: the default stays 1.
    rho = 1.0
    # scale of the fresh noise of each η-step (a sampling temperature; the reference MPD samples with
    # 0.5). It buys validity by narrowing the distribution: simple2d, Table I model, val queries
    # 20 x 50, N=64, scale 1 / 0.7 / 0.5 / 0.3 / 0.2 / 0.1 / 0 gave 66.4 / 72.4 / 76.2 / 79.2 / 81.7 /
    # 83.6 / 85.0 % valid, but success 95 / 90 / 85 % and diversity 0.111 / 0.047 / 0 at 1 / 0.5 / 0
    # (at 0 every sample is the same path), where the dataset's 20 paths per context have diversity
    # 0.187: the samples are already narrower than the data, so a lower scale is a trade, not a
    # correction. The default keeps the unbiased sampler.
    noise_scale = 1.0
    #: training augmentation (fsdbench.data.augment) per robot: (time reversal, segments per path).
    #: x(1 − τ) is a valid path from q_g to q_s; a segment is a valid path between its own ends.
    #: Chosen per environment on its validation queries (20 x 20, N=64):
    #: - simple2d, 9000 steps: none 54.8 %, reversal 55.0 %, reversal + 2 segments 62.3 %;
    #: - warehouse, 8000 steps: none 50 %, reversal + 2 segments 38 % (despite a lower validation loss);
    #: - spheres3d, 4000 steps: none 11.75 / 8.75 % at 2k / 4k steps, reversal 11.0 / 10.75 % (a lower
    #:   validation loss again, 0.0685 against 0.0714): no gain, so the Panda keeps none.
    augmentation = {"pointmass": (True, 2)}
    segment_min = 0.4
    #: spliced paths (fsdbench.data.augment.splices) per training path, per robot. Off: on simple2d
    #: (500 contexts, val queries 20 x 20, N=64, 9000 steps) 2 / 6 per path gave 66.0 / 61.5 %
    #: against 62.3 % without (and 60.5 % / 61.0 % with rho = 2), within the noise, though the
    #: validation loss stopped rising (0.0333 against 0.0367 at 9k steps).
    splices_per_path: dict = {}

    #: model defaults per robot on top of FSDConfig. The Panda predicts v from the paper's inputs
    #: (no octave or random Fourier features of the noisy path): on spheres3d's validation queries
    #: (100 x 20, N=64, 4k steps) 14.9 % against 8.6 % for x0 with the features (paired +6.3, +2.9
    #: to +9.9; a second seed 15.0 %), where `fsdbench diagnose` shows the x0 network corrupting its
    #: nearly clean input at low noise; on warehouse's (8k steps) 64.7 % against 63.5 %, within the
    #: noise. The point mass keeps x0 with the features (RESULTS.md items 12, 36).
    robot_model_defaults: dict = {"panda": {"target": "v", "pos_features": 0, "fourier_features": 0}}

    #: the cpu profile's recipe per point-mass environment, on top of the robot's defaults: the model
    #: settings and training steps that reach issue 4's prior bars (98 % simple2d, 95 % dense2d, valid
    #: at N=64) within its 2-hour training budget on two cores, chosen on the validation queries
    #: (results/RESULTS.md items 26-30, 40): a collision term in the loss (x̂₀'s collision hinge on the
    #: training obstacles, weight 10); on dense2d width 128, the rollout inputs and 1,000 contexts
    #: (`Environment.dataset_defaults`). simple2d keeps the paper's width 64, with 64 Fourier features
    #: instead of 128 and 30k steps: the validation rate of the width-128 recipe (89.8 % at 30k steps
    #: against 89.3 % at 15k, in the same 21 minutes of training) at a training step and planning
    #: times within issue 4's speed bars (38.5 against 86 ms a step in `fsdbench bench`; guided
    #: N=1024 10.4-11.6 against 24.7 s; items 40, 41). Its collision term costs the samples with
    #: t < 0.6 instead of 0.3 (item 41): validation queries 20-219 x 50, N=64, 97.2 against 96.2 %
    #: (paired +1.0, −0.1 to +2.1; the hook's 20 x 20 +5 / +4 / +2.5 points at 10k / 20k / 30k
    #: steps) at the same step time; 60k steps at t < 0.3 gave 95.9 % (−0.3).
    #: Evaluation queries, 50 x 100, prior: simple2d 98.5 % (t < 0.3: 97.6 %, paired +0.9; the
    #: width-128 recipe 98.2 %; the plain x0 loss 71.8 %; items 40, 41), dense2d 97.7 % against
    #: 42.6 % (item 30). The `smoke` and `paper` profiles keep FSDConfig's defaults (the paper's
    #: network and a loss without the collision term); `--set` overrides a recipe, e.g. `--set
    #: collision_loss_tmax=0.3 --set fourier_features=128 --set width=128` rebuilds session 34's
    #: simple2d default.
    profile_env_recipes: dict = {
        "cpu": {
            "simple2d": {"model": {"collision_loss": 10.0, "collision_loss_tmax": 0.6, "fourier_features": 64},
                         "steps": 30_000},
            "dense2d": {"model": {"collision_loss": 10.0, "collision_loss_rollout": 0.2, "width": 128},
                        "steps": 20_000},
        },
    }

    @classmethod
    def recipe(cls, env_name: str | None, profile: str | None) -> dict:
        """The `profile_env_recipes` entry of (profile, environment), or an empty one."""
        return cls.profile_env_recipes.get(profile, {}).get(env_name, {})

    @classmethod
    def model_config(cls, robot_name: str | None = None, env_name: str | None = None, profile: str | None = None,
                     **overrides) -> FSDConfig:
        """FSDConfig's defaults, then the robot's, then the (profile, environment) recipe's, then the
        variant's swapped part, then `overrides`."""
        return replace(FSDConfig(), **{**cls.robot_model_defaults.get(robot_name, {}),
                                       **cls.recipe(env_name, profile).get("model", {}), **cls.model_overrides,
                                       **overrides})

    @staticmethod
    def new_model(env, cfg: FSDConfig, N: int, scale: list[float] | None = None):
        """A freshly initialised FunctionSpaceDiffusion for `env` (training and `fsdbench bench`),
        with the training setting's cost attached where its loss has a collision term."""
        from fsdbench.diffusion.function_space import FunctionSpaceDiffusion

        model = FunctionSpaceDiffusion(env.robot.dof, asdict(cfg), env.robot.q_lower.tolist(),
                                       env.robot.q_upper.tolist(), scale, train_N=N,
                                       obstacles=training_obstacles(env) if cfg.clearance_scales else None,
                                       robot=env.robot_name if cfg.needs_robot else None)
        if cfg.collision_loss:
            from fsdbench.diffusion.guidance import TrajectoryCost

            model.train_cost = TrajectoryCost(env, "train", cfg.collision_loss_margin)
        return model

    #: guidance settings per environment on top of GuideConfig (tuned on that environment's validation
    #: queries, extra setting, N=64). dense2d (10 queries x 50 samples, 10k-step model): weight 1 / 2 /
    #: 4 / 10 gave 27.8 / 50.2 / 40.0 / 8.6 % valid (unguided 0.8 %): in a dense field the strong
    #: steps that suit simple2d push samples into neighbouring obstacles.
    #: Guide-only steps after the chain (30 queries x 50 samples, extra setting, N=64), extra_steps
    #: 4 / 20 / 40: simple2d 88.3 / 95.5 / 96.5 % valid (success 100 %); dense2d 48.7 / 62.1 / 65.5 %
    #: (success 80 / 87 / 87 %); 10 inner steps instead of 5 gave 59.2 %, margin 0.05 34.5 %.
    #: More, on the reference set of the validation stream (Table I models, 50 samples, N=64; each
    #: step is one cost gradient, no network evaluation, and moves only samples still in collision):
    #: simple2d 40 / 80 / 160 gave 97.7 / 99.3 / 98.9 % on queries 0-29 (weight 20: 95.5, 10 inner
    #: steps: 97.1) and 40 / 80 / 120 gave 96.3 / 99.4 / 99.2 % on queries 30-69; dense2d 40 / 80 /
    #: 160 / 320 gave 59.1 / 65.5 / 72.2 / 72.4 % on queries 0-29 and 40 / 160 gave 78.2 / 86.1 % on
    #: queries 30-59, success unchanged (80 / 93 %). So simple2d takes 80 and dense2d 160.
    #: warehouse (session 17, its 16k-step model, validation reference set, N=64): 4 / 20 / 40 / 80
    #: gave 97.5 / 98.8 / 98.8 / 98.8 % on queries 0-5 (40 samples), 20 and 80 both 99.4 % on
    #: queries 14-39 (20 samples) and every setting 100 % on 6-13, so it takes 20, where the curve
    #: flattens. spheres3d (session 18, its rebuilt 4k-step model, validation reference set, N=64,
    #: 40 samples): 4 / 20 / 40 / 80 / 160 gave 62.2 / 67.8 / 68.8 / 71.0 / 77.5 % on queries 0-9
    #: (success 80 / 90 / 100 / 100 / 100 %) and 4 / 80 / 160 gave 58.8 / 63.3 / 67.3 % on queries
    #: 10-19, so it takes 160 (each step is a kinematics gradient at the 128 guidance waypoints).
    #: The Panda (6 validation queries x 40 samples, extra setting, N=64, 16k / 4k-step models): at
    #: the point-mass weight 10, spheres3d guidance drove joints up to 9 rad past their limits (3.3 %
    #: valid, 232 of 240 failing on limits); weight 0.3 / 1 / 3 gave 47.5 / 61.2 / 50.4 %, and with
    #: the joint-limit hinge (weight 5) weight 2 / 3 gave 65.0 / 57.1 % (success 83 %). warehouse:
    #: weight 1 / 3 / 10 gave 66.7 / 83.3 / 89.6 %; with the hinge 10 / 20 / 40 gave 91.2 / 97.1 /
    #: 77.9 % (success 100 %). Guidance cost on 128 waypoints at any N (K = 32 modes are resolved by far fewer):
    #: guided planning at N=1024 costs about what N=128 does instead of 16x N=64.
    env_guide_defaults = {"simple2d": {"extra_steps": 80}, "dense2d": {"weight": 2.0, "extra_steps": 160},
                          "spheres3d": {"weight": 2.0, "limits_weight": 5.0, "grid": 128, "extra_steps": 160},
                          "warehouse": {"weight": 20.0, "limits_weight": 5.0, "grid": 128,
                                        "extra_steps": 20}}

    def guide_config(self) -> GuideConfig:
        return replace(GuideConfig(), **{**self.env_guide_defaults.get(self.env.name, {}),
                                         **self.options.get("guide_overrides", {})})

    def sampler_options(self) -> dict:
        """The DDIM sampler's keyword arguments: the class defaults, overridden by the planner's options."""
        return {"steps": int(self.options.get("steps", self.ddim_steps)),
                "eta": float(self.options.get("eta", self.eta)), "rho": float(self.options.get("rho", self.rho)),
                "noise_scale": float(self.options.get("noise_scale", self.noise_scale))}

    def settings(self, guide: bool) -> dict:
        out = {**super().settings(guide), **self.sampler_options()}
        if guide:
            out["guide"] = self.without_later_defaults(asdict(self.guide_config()), GuideConfig.LATER_FIELDS)
        # the values that reproduce the sampler from before each option existed
        return self.without_later_defaults(out, {"rho": 1.0, "noise_scale": 1.0})

    def plan(self, problem: Problem, n_samples: int, N: int, guide: bool = False) -> np.ndarray:
        from fsdbench.diffusion.guidance import TrajectoryCost
        from fsdbench.diffusion.sampling import ddim_sample

        self.check_N(N)
        model = self.load()
        gen, q_s, q_g = self.sampling_inputs(problem, n_samples)
        gcfg = self.guide_config() if guide else None
        cost = TrajectoryCost.from_config(self.env, problem.setting, gcfg) if guide else None
        out = ddim_sample(model, q_s, q_g, N, cost=cost, guide=gcfg, generator=gen, **self.sampler_options())
        out = out.double().numpy()
        out[:, 0], out[:, -1] = problem.q_start, problem.q_goal  # float32 -> float64 round-off only
        return out

    @classmethod
    def train(cls, env_name: str, profile: str = "cpu", steps: int | None = None, N: int = 64,
              console=None, progress: bool = True, eval_every: int | None = None,
              dataset_profile: str | None = None, seed: int | None = None, contexts: int | None = None,
              stop_at_step: int | None = None,
              time_budget: float | None = None, segments: int | None = None, reverse: bool | None = None,
              splices: int | None = None, train_overrides: dict | None = None, tag: str = "",
              extra_data=None, **model_overrides):
        import torch

        from fsdbench import spectral
        from fsdbench.diffusion.function_space import FunctionSpaceDiffusion
        from fsdbench.diffusion.training import TrainConfig, train
        from fsdbench.registry import get_env
        from fsdbench.runtime import torch_setup

        torch_setup()
        env = get_env(env_name)
        cfg = cls.model_config(env.robot_name, env_name, profile, **model_overrides)
        steps = cls.recipe(env_name, profile).get("steps") if steps is None else steps
        tcfg = TrainConfig.for_profile(profile, steps=steps, eval_every=eval_every, seed=seed,
                                       **(train_overrides or {}))
        data = training_dataset(env_name, dataset_profile or profile, contexts, extra_data)
        tag = extra_data_tag(data, tag)
        x = torch.as_tensor(data.at_resolution(N))
        q_s = torch.as_tensor(data.start, dtype=torch.float32)
        q_g = torch.as_tensor(data.goal, dtype=torch.float32)
        prior = cfg.prior()
        b_raw = spectral.dst_coeffs(spectral.zero_end(x, q_s, q_g), cfg.modes)
        scale = FunctionSpaceDiffusion.fit_scale(b_raw, prior)
        torch.manual_seed(tcfg.seed)  # the initial weights depend on the seed only
        model = cls.new_model(env, cfg, N, scale.tolist())
        full = {"b0": b_raw / scale, "q_s": q_s, "q_g": q_g}
        train_data, val_data = split_train_val(full, data.context, tcfg.seed)
        default_reverse, default_segments = cls.augmentation.get(env.robot_name, (False, 0))
        reverse = default_reverse if reverse is None else reverse
        segments = default_segments if segments is None else segments
        splices = cls.splices_per_path.get(env.robot_name, 0) if splices is None else splices
        if segments or reverse or splices:
            from fsdbench.data.augment import augmented_paths

            train_paths = x[~torch.as_tensor(split_contexts(data.context, seed=tcfg.seed))].numpy()
            aug = torch.as_tensor(augmented_paths(train_paths, reverse, segments, cls.segment_min,
                                                  np.random.default_rng(tcfg.seed)))
            if splices:
                aug = torch.cat([aug, valid_splices(env, model, train_paths, splices,
                                                    np.random.default_rng(tcfg.seed + 1), console)])
            ab = model.to_coeffs(aug, aug[:, 0], aug[:, -1])
            train_data = {"b0": torch.cat([train_data["b0"], ab]), "q_s": torch.cat([train_data["q_s"], aug[:, 0]]),
                          "q_g": torch.cat([train_data["q_g"], aug[:, -1]])}
        meta = training_meta(cls.name, env_name, data, N, profile, segments=segments, reverse=reverse,
                             splices=splices, **({"extra_data_dir": str(extra_data)} if extra_data else {}))
        hook = curve_hook(cls, env, tcfg)
        out_dir = model_dir(cls.name, env_name, tag)
        if console:
            console.print(f"{cls.name} on {env_name}: {len(train_data['b0'])} train / {len(val_data['b0'])} val "
                          f"trajectories from {data.id}; {sum(p.numel() for p in model.parameters()):,} "
                          f"parameters; {tcfg.steps} steps -> {out_dir}")
        return train(model, train_data, val_data, tcfg, out_dir, meta, console=console, progress=progress,
                     eval_hook=hook, stop_at_step=stop_at_step, time_budget=time_budget)


def training_obstacles(env) -> dict:
    """The training-setting obstacles as plain lists (a model init argument of the clearance
    features; the sphere radii come with the robot)."""
    return {k: v.tolist() for k, v in env.obstacles("train").arrays().items()}


class FSDMPFNOPlanner(FSDMPPlanner):
    name = "fsdmp-fno"
    description = "Ablation: FSD-MP with periodic FFT spectral layers (standard FNO)"
    model_overrides = {"basis": "fft"}


class FSDMPWhitePlanner(FSDMPPlanner):
    name = "fsdmp-white"
    description = "Ablation: FSD-MP with white (identity-covariance) noise"
    model_overrides = {"white": True}


class FSDMPUNetPlanner(FSDMPPlanner):
    name = "fsdmp-unet"
    description = "Ablation: FSD-MP with a temporal U-Net backbone (resolution-dependent)"
    model_overrides = {"backbone": "unet"}


def valid_splices(env, model, paths: np.ndarray, per_path: int, rng: np.random.Generator, console=None):
    """Spliced paths that stay valid as the model sees them (band-limited to its K modes)."""
    import torch

    from fsdbench.data.augment import splices
    from fsdbench.geometry.validity import ValidityChecker

    pool = np.concatenate([paths, paths[:, ::-1]])  # both directions of every path can be joined
    cand = torch.as_tensor(splices(pool, per_path * len(paths), radius=0.01, min_cos=0.7, rng=rng))
    q_s, q_g = cand[:, 0], cand[:, -1]
    seen = model.to_trajectory(model.to_coeffs(cand, q_s, q_g), q_s, q_g, cand.shape[1])
    keep = torch.as_tensor(ValidityChecker(env, "train").check(seen).valid)
    if console:
        console.print(f"splices: {int(keep.sum())} of {len(cand)} candidates valid at {model.cfg.modes} modes")
    return cand[keep]


def _bench_model(cls, env, batch: int, N: int, profile: str = "cpu"):
    """A freshly initialised model of `profile`'s recipe for `env` and a synthetic batch (for
    `fsdbench bench`)."""
    import torch

    cfg = cls.model_config(env.robot_name, env.name, profile)
    dof = env.robot.dof
    model = cls.new_model(env, cfg, N)
    g = torch.Generator().manual_seed(0)
    lo, hi = torch.as_tensor(env.robot.q_lower).float(), torch.as_tensor(env.robot.q_upper).float()
    q = lambda: lo + (hi - lo) * torch.rand(batch, dof, generator=g)  # noqa: E731
    return model, {"b0": torch.randn(batch, cfg.modes, dof, generator=g) * 0.3, "q_s": q(), "q_g": q()}


FSDMPPlanner.bench_model = classmethod(_bench_model)
