"""FSD-MP: function-space diffusion with a DST-FNO (the paper's method), and its variants.

`fsdmp` trains the paper's objective. The variants differ from it in exactly one swapped part:
  fsdmp-cl     a collision hinge on the clean estimate x̂₀ added to the loss (an extension, not the paper's)
  fsdmp-fno    periodic FFT spectral layers instead of DST layers (Table II)
  fsdmp-white  identity (white) noise covariance instead of Matérn (Table II)
  fsdmp-unet   a temporal U-Net backbone instead of the DST-FNO (Table II)
Their defaults are data, in planners/fsdmp/recipes.py.
"""

from __future__ import annotations

from dataclasses import asdict, replace

import numpy as np

from fsdbench.diffusion.function_space import FSDConfig
from fsdbench.diffusion.guidance import GuideConfig
from fsdbench.learned import (
    LearnedPlanner,
    collision_cost,
    curve_hook,
    extra_data_tag,
    model_dir,
    split_contexts,
    split_train_val,
    training_dataset,
    training_meta,
    with_profile_budget,
)
from fsdbench.planner import Problem
from planners.fsdmp import recipes


class FSDMPPlanner(LearnedPlanner):
    name = "fsdmp"
    description = "FSD-MP (the paper's method): function-space diffusion, DST-FNO, the paper's training objective"
    #: the variant's swapped part, on top of FSDConfig, the robot's defaults and the recipe
    model_overrides: dict = {}
    #: the planner whose recipe a variant without one of its own trains (planners/fsdmp/recipes.py)
    recipe_base = "fsdmp"
    settable_config = FSDConfig
    ddim_steps = recipes.SAMPLER["steps"].value
    eta = recipes.SAMPLER["eta"].value
    rho = recipes.SAMPLER["rho"].value
    noise_scale = recipes.SAMPLER["noise_scale"].value
    clamp_x0 = recipes.SAMPLER["clamp_x0"].value
    tuning_grid = {"lr": (3e-4, 1e-3), "width": (64, 128, 256)}

    @classmethod
    def recipe(cls, env_name: str | None, profile: str | None) -> recipes.Recipe:
        """The recipe of (profile, environment): the planner's own, else its base planner's, else empty."""
        for name in (cls.name, cls.recipe_base):
            found = recipes.RECIPES.get(name, {}).get(profile, {}).get(env_name)
            if found is not None:
                return found
        return recipes.Recipe()

    @classmethod
    def training_steps(cls, env_name: str, profile: str, N: int = 64) -> int:
        return cls.recipe(env_name, profile).steps or super().training_steps(env_name, profile, N)

    @classmethod
    def model_config(cls, robot_name: str | None = None, env_name: str | None = None, profile: str | None = None,
                     **overrides) -> FSDConfig:
        """FSDConfig's defaults, then the robot's, then the (profile, environment) recipe's, then the
        variant's swapped part, then `overrides`."""
        robot = recipes.ROBOT_MODEL.get(robot_name)
        return replace(FSDConfig(), **{**(robot.value if robot else {}), **cls.recipe(env_name, profile).model,
                                       **cls.model_overrides, **overrides})

    @classmethod
    def default_model_config(cls, env_name: str, profile: str) -> FSDConfig:
        from fsdbench.registry import get_env

        return cls.model_config(get_env(env_name).robot_name, env_name, profile)

    @staticmethod
    def new_model(env, cfg: FSDConfig, N: int, scale: list[float] | None = None,
                  data_range: list[list[float]] | None = None):
        """A freshly initialised FunctionSpaceDiffusion for `env` (training and `fsdbench bench`);
        `data_range`: the training paths' per-joint [min, max] (what `clamp_x0` clamps to)."""
        from fsdbench.diffusion.function_space import FunctionSpaceDiffusion

        model = FunctionSpaceDiffusion(env.robot.dof, asdict(cfg), env.robot.q_lower.tolist(),
                                       env.robot.q_upper.tolist(), scale, train_N=N,
                                       obstacles=training_obstacles(env) if cfg.clearance_scales else None,
                                       robot=env.robot_name if cfg.needs_robot else None,
                                       data_range=data_range)
        return model

    @classmethod
    def train_settings(cls, env_name: str, profile: str = "cpu") -> dict:
        from fsdbench.registry import get_env

        return cls.collision_settings(cls.model_config(get_env(env_name).robot_name, env_name, profile))

    @staticmethod
    def collision_settings(cfg: FSDConfig) -> dict:
        """The training loop's collision term as the model config declares it (TrainConfig fields)."""
        if not cfg.collision_loss:
            return {}
        return {"collision_weight": cfg.collision_loss, "collision_margin": cfg.collision_loss_margin,
                "collision_tmax": cfg.collision_loss_tmax}

    guidance_keys = ("weight", "extra_steps")
    tuned_guidance = {"dense2d": {"extra_steps": 320}, "simple2d": {}, "spheres3d": {"extra_steps": 320}}

    def guide_values(self) -> dict:
        return asdict(self.guide_config())

    def guide_options(self, values: dict) -> dict:
        return {**self.options, "guide_overrides": {**self.options.get("guide_overrides", {}), **values}}

    def guide_config(self) -> GuideConfig:
        env_default = recipes.GUIDANCE.get(self.env.name)
        return replace(GuideConfig(), **{**(env_default.value if env_default else {}), **self.tuned_guidance_values(),
                                         **self.options.get("guide_overrides", {})})

    def sampler_options(self) -> dict:
        """The DDIM sampler's keyword arguments: the class defaults, overridden by the planner's options."""
        return {"steps": int(self.options.get("steps", self.ddim_steps)),
                "eta": float(self.options.get("eta", self.eta)), "rho": float(self.options.get("rho", self.rho)),
                "noise_scale": float(self.options.get("noise_scale", self.noise_scale)),
                "clamp_x0": bool(self.options.get("clamp_x0", self.clamp_x0))}

    def settings(self, guide: bool) -> dict:
        out = {**super().settings(guide), **self.sampler_options()}
        if guide:
            out["guide"] = self.without_later_defaults(asdict(self.guide_config()), GuideConfig.LATER_FIELDS)
        # the values that reproduce the sampler from before each option existed
        return self.without_later_defaults(out, {"rho": 1.0, "noise_scale": 1.0, "clamp_x0": False})

    def sample(self, problem: Problem, n_samples: int, N: int, guide: bool = False):
        from fsdbench.diffusion.guidance import TrajectoryCost
        from fsdbench.diffusion.sampling import ddim_sample

        model = self.load()
        gen, q_s, q_g = self.sampling_inputs(problem, n_samples)
        gcfg = self.guide_config() if guide else None
        cost = TrajectoryCost.from_config(self.env, problem.setting, gcfg) if guide else None
        return ddim_sample(model, q_s, q_g, N, cost=cost, guide=gcfg, generator=gen, **self.sampler_options())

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
        from fsdbench.diffusion.training import TrainConfig, length_label, train
        from fsdbench.registry import get_env
        from fsdbench.runtime import torch_setup

        torch_setup()
        env = get_env(env_name)
        cfg = cls.model_config(env.robot_name, env_name, profile, **model_overrides)
        recipe = cls.recipe(env_name, profile)
        steps = recipe.steps if steps is None else steps
        contexts = recipe.contexts if contexts is None else contexts
        tcfg = TrainConfig.for_profile(profile, steps=steps, eval_every=eval_every, seed=seed,
                                       **with_profile_budget(env_name, profile, steps,
                                                             {**cls.collision_settings(cfg), **(train_overrides or {})}))
        data = training_dataset(env_name, dataset_profile or profile, contexts, extra_data)
        tag = extra_data_tag(data, tag)
        x = torch.as_tensor(data.at_resolution(N))
        q_s = torch.as_tensor(data.start, dtype=torch.float32)
        q_g = torch.as_tensor(data.goal, dtype=torch.float32)
        prior = cfg.prior()
        b_raw = spectral.dst_coeffs(spectral.zero_end(x, q_s, q_g), cfg.modes)
        scale = FunctionSpaceDiffusion.fit_scale(b_raw, prior)
        torch.manual_seed(tcfg.seed)  # the initial weights depend on the seed only
        model = cls.new_model(env, cfg, N, scale.tolist(), [x.amin(dim=(0, 1)).tolist(), x.amax(dim=(0, 1)).tolist()])
        full = {"b0": b_raw / scale, "q_s": q_s, "q_g": q_g}
        train_data, val_data = split_train_val(full, data.context, tcfg.seed)
        augmentation = recipes.AUGMENTATION.get(env.robot_name)
        default_reverse, default_segments = augmentation.value if augmentation else (False, 0)
        reverse = default_reverse if reverse is None else reverse
        segments = default_segments if segments is None else segments
        if splices is None:
            splices = recipes.SPLICES[env.robot_name].value if env.robot_name in recipes.SPLICES else 0
        if segments or reverse or splices:
            from fsdbench.data.augment import augmented_paths

            train_paths = x[~torch.as_tensor(split_contexts(data.context, seed=tcfg.seed))].cpu().numpy()
            aug = torch.as_tensor(augmented_paths(train_paths, reverse, segments, recipes.SEGMENT_MIN,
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
                          f"parameters; {length_label(tcfg)} -> {out_dir}")
        return train(model, train_data, val_data, tcfg, out_dir, meta, console=console, progress=progress,
                     eval_hook=hook, stop_at_step=stop_at_step, time_budget=time_budget,
                     collision_cost=collision_cost(env, tcfg))


def training_obstacles(env) -> dict:
    """The training-setting obstacles as plain lists (a model init argument of the clearance
    features; the sphere radii come with the robot)."""
    return {k: v.tolist() for k, v in env.obstacles("train").arrays().items()}


class FSDMPCLPlanner(FSDMPPlanner):
    name = "fsdmp-cl"
    description = "Extension: FSD-MP trained with a collision hinge on x̂₀ added to the paper's loss"
    model_overrides = {"collision_loss": 10.0}
    tuned_guidance = {"dense2d": {"extra_steps": 320}, "simple2d": {"weight": 10 / 3},
                      "spheres3d": {"extra_steps": 320}}


class FSDMPClampPlanner(FSDMPPlanner):
    table_block = "probe"
    name = "fsdmp-clamp"
    description = "Sampler option: fsdmp's models with x̂₀ clamped to the training data's range (MPD's)"
    model_of = "fsdmp"
    clamp_x0 = True


class FSDMPFNOPlanner(FSDMPPlanner):
    table_block = "ablation"
    name = "fsdmp-fno"
    description = "Ablation: FSD-MP with periodic FFT spectral layers (standard FNO)"
    model_overrides = {"basis": "fft"}


class FSDMPWhitePlanner(FSDMPPlanner):
    table_block = "ablation"
    name = "fsdmp-white"
    description = "Ablation: FSD-MP with white (identity-covariance) noise"
    model_overrides = {"white": True}


class FSDMPUNetPlanner(FSDMPPlanner):
    table_block = "ablation"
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

    from fsdbench.device import rand, randn

    cfg = cls.model_config(env.robot_name, env.name, profile)
    dof = env.robot.dof
    # no data: the joint limits stand in for the data range (`clamp_x0` then costs what it costs)
    model = cls.new_model(env, cfg, N, data_range=[env.robot.q_lower.tolist(), env.robot.q_upper.tolist()])
    g = torch.Generator().manual_seed(0)
    lo, hi = torch.as_tensor(env.robot.q_lower).float(), torch.as_tensor(env.robot.q_upper).float()
    q = lambda: lo + (hi - lo) * rand((batch, dof), g)  # noqa: E731
    return model, {"b0": randn((batch, cfg.modes, dof), g) * 0.3, "q_s": q(), "q_g": q()}


FSDMPPlanner.bench_model = classmethod(_bench_model)
