"""Shared machinery of learned planner plugins: model locations, checkpoint loading, training data."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fsdbench.errors import CorruptArtifact, UserError
from fsdbench.planner import Planner


def model_dir(method: str, env_name: str, tag: str = "") -> Path:
    from fsdbench.runtime import workdir

    return workdir() / "models" / method / (env_name + (f"-{tag}" if tag else ""))


def split_contexts(context: np.ndarray, val_fraction: float = 0.05, seed: int = 0) -> np.ndarray:
    """Boolean mask of trajectories whose context is held out for validation (whole contexts)."""
    ids = np.unique(context)
    rng = np.random.default_rng(seed + 12345)
    n_val = max(1, int(round(len(ids) * val_fraction))) if len(ids) > 1 else 0
    val_ids = rng.choice(ids, size=n_val, replace=False) if n_val else np.array([], dtype=ids.dtype)
    return np.isin(context, val_ids)


def with_profile_budget(env_name: str, profile: str, steps: int | None, overrides: dict | None) -> dict:
    """TrainConfig overrides plus the environment's training budget at `profile`
    (`Environment.train_budget_tflop`), unless the run sets its own steps or budget (`--steps`,
    `--budget-tflop`): every learned planner of an environment trains for the same FLOPs."""
    from fsdbench.registry import get_env

    out = dict(overrides or {})
    budget = get_env(env_name).train_budget_tflop.get(profile)
    if budget is not None and steps is None and "steps" not in out and out.get("budget_tflop") is None:
        out["budget_tflop"] = budget
    return out


class LearnedPlanner(Planner):
    """A planner backed by a trained model: the work directory's <workdir>/models/<name>/<env>[-tag]/last.pt,
    else the shipped results/models/<name>/<env>[-tag]/ (`resolve_model_path`)."""

    learned = True
    model_tag: str = ""
    #: TrainConfig overrides of the planner's training (a `-cl` variant: the collision term)
    train_defaults: dict = {}

    @classmethod
    def train_settings(cls, env_name: str, profile: str = "cpu") -> dict:
        """The TrainConfig overrides the planner trains with in `env_name` at `profile` (`fsdbench
        bench` times its training step with them)."""
        return dict(cls.train_defaults)
    #: whether `<name>@<tag>` selects a probe model (models/<name>/<env>-<tag>, from `train --set`)
    takes_model_tag = True
    #: whether the planner keeps one checkpoint per trajectory resolution N (mpd-retrain) rather
    #: than one model for every N
    model_per_N = False
    #: the model-config dataclass whose fields `fsdbench train --set KEY=VALUE` may set, next to the
    #: TrainConfig fields; None: the planner's train() takes no --set
    settable_config: type | None = None
    #: `fsdbench tune`'s grid: `--set` keys and their values, at most 6 combinations; the same effort
    #: for every planner (docs/decisions.md: tuning-protocol). Empty: not tunable.
    tuning_grid: dict[str, tuple] = {}
    #: a sampler variant names the planner whose models it samples (it trains none of its own)
    model_of: str | None = None
    #: the guidance options that `fsdbench tune --guidance` varies: (the cost weight, the number of
    #: guidance steps), keys of `guide_values`; None: no guidance grid
    guidance_keys: tuple[str, str] | None = None
    #: the grid about the planner's own guidance: weight x (1/3, 1, 3), steps x (1, 2), the same
    #: for every planner (docs/decisions.md: tuning-protocol)
    GUIDANCE_FACTORS = ((1 / 3, 1.0, 3.0), (1, 2))

    #: environment -> the guidance values `fsdbench tune --guidance` chose for this planner's cpu
    #: models, over its defaults (docs/decisions.md: tuning-protocol; {}: its defaults won); each
    #: variant has its own
    tuned_guidance: dict[str, dict] = {}

    @classmethod
    def default_model_config(cls, env_name: str, profile: str):
        """The model config a plain `fsdbench train` builds in `env_name` at `profile` (the
        settable config's defaults; a planner with per-environment recipes overrides this)."""
        return cls.settable_config() if cls.settable_config else None

    @classmethod
    def current_setting(cls, env_name: str, profile: str) -> dict:
        """The values of the tuning grid's keys that a plain `fsdbench train` uses: the row of its
        grid that `fsdbench tune` marks current."""
        from fsdbench.diffusion.training import TrainConfig

        train = TrainConfig.for_profile(profile, **cls.train_settings(env_name, profile))
        model = cls.default_model_config(env_name, profile)
        return {k: getattr(model, k) if model is not None and hasattr(model, k) else getattr(train, k)
                for k in cls.tuning_grid}

    def tuned_guidance_values(self) -> dict:
        """This planner's tuned guidance in its environment; a variant does not inherit its parent's
        (it was tuned, or not, on its own models)."""
        return dict(type(self).__dict__.get("tuned_guidance", {}).get(self.env.name, {}))

    def guide_values(self) -> dict:
        """The guidance settings the planner samples with now (defaults < tuned < options)."""
        raise NotImplementedError(f"{self.name} declares guidance_keys but no guide_values")

    def guide_options(self, values: dict) -> dict:
        """The planner options that make it guide with `values` (guidance keys and their values)."""
        return {**self.options, **values}

    def guidance_grid(self) -> list[dict]:
        """`fsdbench tune --guidance`'s settings: each a dict of guidance values, the current one
        among them; empty where the planner declares no guidance keys."""
        if self.guidance_keys is None:
            return []
        w_key, s_key = self.guidance_keys
        now = self.guide_values()
        weights, steps = self.GUIDANCE_FACTORS
        return [{w_key: float(now[w_key]) * w, s_key: max(1, round(int(now[s_key]) * k))}
                for w in weights for k in steps]

    @classmethod
    def model_name(cls) -> str:
        """The planner whose models this one loads: `model_of`, else itself."""
        return cls.model_of or cls.name

    def __init__(self, env, checkpoint: Path | None = None, **options):
        super().__init__(env, **options)
        self.checkpoint_path = checkpoint or resolve_model_path(self.model_name(), env.name, self.tag_for(options))
        self._model = None
        self._ckpt = None

    @classmethod
    def training_steps(cls, env_name: str, profile: str, N: int = 64) -> int:
        """The steps `train` runs in `env_name` at `profile` without --steps: the environment's budget
        over the FLOPs of one step of a fresh model (`bench_model`), else the profile's steps (the
        paper profile: the reference's budget where the planner has one)."""
        from fsdbench.diffusion.training import TrainConfig, step_flops, steps_for_budget
        from fsdbench.registry import get_env

        env = get_env(env_name)
        cfg = TrainConfig.for_profile(profile)
        budget = env.train_budget_tflop.get(profile)
        if budget is None or not hasattr(cls, "bench_model"):
            return cfg.steps
        from fsdbench.evaluation.bench import bench_model

        model, batch = bench_model(cls, env, cfg.batch_size, N, profile)
        return steps_for_budget(budget, step_flops(model, batch))

    @classmethod
    def tag_for(cls, options: dict) -> str:
        return options.get("model_tag") or cls.model_tag

    def settings(self, guide: bool) -> dict:
        out = super().settings(guide)
        # which model is recorded as its checkpoint id; the tag only found the file
        out["options"] = {k: v for k, v in out["options"].items() if k != "model_tag"}
        if guide and self.guidance_keys is not None:  # a changed guidance default redoes guided rows
            out["guide"] = self.guide_values()
        return out

    @classmethod
    def train_command(cls, env_name: str, **options) -> str:
        cmd = f"fsdbench train {cls.model_name()} --env {env_name}"
        tag = options.get("model_tag")
        return cmd + (f" with the --set options that make the tag '{tag}'" if tag else "")

    def load(self):
        if self._model is None:
            self._model, self._ckpt = load_model_file(self, self.checkpoint_path,
                                                      self.train_command(self.env.name, **self.options))
        return self._model

    @property
    def model_origin(self) -> str:
        """Which model the planner plans with: work directory or shipped, path, sha256 prefix."""
        self.load()
        where = "shipped" if self._ckpt.get("origin") == "shipped" else "work directory"
        return f"{self.name} {self.env.name}: {where} model {self.checkpoint_path} (sha256 {self._ckpt['sha256'][:12]})"

    def sample(self, problem, n_samples: int, N: int, guide: bool = False):
        """[n_samples, N, dof] samples of the planner's sampler, a tensor on the current device
        (`fsdbench.device`); `plan` returns them as float64 with the query's exact endpoints."""
        raise NotImplementedError

    def plan(self, problem, n_samples: int, N: int, guide: bool = False) -> np.ndarray:
        from fsdbench.device import to_numpy

        self.check_N(N)
        out = to_numpy(self.sample(problem, n_samples, N, guide).double())
        out[:, 0], out[:, -1] = problem.q_start, problem.q_goal  # float32 -> float64 round-off only
        return out

    def sampling_inputs(self, problem, n_samples: int):
        """(generator seeded by the `seed` option, q_s [n, dof], q_g [n, dof]) for a batched sampler."""
        import torch

        gen = torch.Generator().manual_seed(int(self.options.get("seed", 0)))
        q_s = torch.as_tensor(problem.q_start, dtype=torch.float32).expand(n_samples, -1).contiguous()
        q_g = torch.as_tensor(problem.q_goal, dtype=torch.float32).expand(n_samples, -1).contiguous()
        return gen, q_s, q_g

    def training_split(self):
        """(dataset, held-out mask per trajectory) of the loaded checkpoint's training run: the same
        dataset and context count, and the same validation contexts as `split_train_val` chose."""
        from fsdbench.data import dataset as ds_mod

        self.load()
        data = ds_mod.load(Path(self._ckpt["dataset_dir"]))
        dataset_id = self._ckpt["dataset_id"]
        used = ds_mod.Dataset.contexts_in_id(dataset_id)
        # a distilled set may have grown since (`fsdbench distill --queries` extends it): take the
        # pairs the run trained on, which its id names
        extra_id = ds_mod.Dataset.extra_in_id(dataset_id)
        extra_pairs = ds_mod.Dataset.contexts_in_id(extra_id) if extra_id else None
        data = select_training_data(data, used if used < len(data.contexts) else None,
                                    self._ckpt.get("extra_data_dir"), extra_pairs)
        return data, split_contexts(data.context, seed=self._ckpt.get("train_config", {}).get("seed", 0))

    @property
    def checkpoint_info(self) -> dict:
        self.load()
        info = {k: self._ckpt.get(k) for k in ("step", "dataset_id", "train_seconds", "train_flops", "val_loss")}
        return {**info, "checkpoint_id": self.checkpoint_id}

    @property
    def checkpoint_id(self) -> str:
        """The first 16 hex digits of the loaded checkpoint's SHA-256 (its identity in the results store)."""
        self.load()
        return self._ckpt["sha256"][:16]


def print_model_origin(console, planner) -> None:
    """Say which model a learned planner plans with (work directory or shipped, path, sha256)."""
    if console is not None and getattr(planner, "learned", False):
        console.print(f"model: {planner.model_origin}", markup=False, highlight=False)


def resolve_model_path(method: str, env_name: str, tag: str = "") -> Path:
    """The model a planner uses: the work directory's checkpoint when it exists, else the shipped
    model's directory (`fsdbench.shipped`) when there is one, else the work directory's path
    (which `load_model_file` then reports as missing). FSDBENCH_MODEL_SOURCE=shipped skips the work
    directory (`reproduce --from-shipped`)."""
    import os

    from fsdbench import shipped

    ship = shipped.model_path(method, env_name, tag)
    if os.environ.get("FSDBENCH_MODEL_SOURCE", "auto") == "shipped":
        return ship
    work = model_dir(method, env_name, tag) / "last.pt"
    if work.exists():
        return work
    return ship if (ship / shipped.MANIFEST).exists() else work


def load_model_file(planner, path: Path, command: str, what: str = ""):
    """(model, checkpoint record) from a work-directory checkpoint or a shipped model directory;
    UserError naming `command` when there is neither, CorruptArtifact when the file or its model
    cannot be read."""
    from fsdbench import shipped
    from fsdbench.device import current
    from fsdbench.diffusion.checkpoint import load_checkpoint
    from fsdbench.diffusion.training import load_model
    from fsdbench.runtime import torch_setup

    torch = torch_setup()
    path = Path(path)
    if path.is_dir() or path.is_relative_to(shipped.root()):  # a shipped model (or its missing directory)
        ck = shipped.load(path)
    elif not path.exists():
        raise UserError(f"no trained {planner.name} model for {planner.env.name}{what} ({path}); run `{command}`")
    else:
        ck = load_checkpoint(path)
    if not isinstance(ck, dict):
        raise CorruptArtifact(f"checkpoint {path} does not hold a checkpoint record")
    if ck.get("env") != planner.env.name:
        raise UserError(f"model {path} was trained on '{ck.get('env')}', not '{planner.env.name}'")
    try:
        with torch.device("cpu"):  # rebuilt and filled on the CPU, then moved to the current device
            model = load_model(ck)
        model = model.to(current())
    except (KeyError, RuntimeError, TypeError, ValueError, AttributeError, ImportError) as exc:
        raise CorruptArtifact(f"model {path} cannot rebuild its model: {exc}") from None
    return model, ck


def split_train_val(full: dict, context: np.ndarray, seed: int) -> tuple[dict, dict]:
    """Split tensors (one row per trajectory) into train / validation by held-out contexts."""
    import torch

    val = torch.as_tensor(split_contexts(context, seed=seed))
    return {k: v[~val] for k, v in full.items()}, {k: v[val] for k, v in full.items()}


def training_dataset(env_name: str, profile: str, contexts: int | None = None, extra_data: Path | None = None):
    """The dataset a learned planner trains on: the one of `profile`, or its first `contexts` contexts,
    followed by the distilled dataset `extra_data` when given (`fsdbench.data.distill`)."""
    from fsdbench.data import dataset as ds_mod

    return select_training_data(ds_mod.load(ds_mod.find(env_name, profile)), contexts, extra_data)


def select_training_data(data, contexts: int | None = None, extra_data: Path | str | None = None,
                         extra_pairs: int | None = None):
    """An expert dataset's first `contexts` contexts (all when None), followed by the distilled
    dataset at `extra_data` (its first `extra_pairs` pairs; all when None) when given."""
    data = data if contexts is None else data.first_contexts(int(contexts))
    if extra_data:
        from fsdbench.data import distill

        extra = distill.load(Path(extra_data))
        if extra_pairs is not None and extra_pairs < len(extra.contexts):
            extra = extra.first_contexts(int(extra_pairs))
        data = data.merged(extra)
    return data


def extra_data_tag(data, tag: str = "") -> str:
    """The model tag of a training run on expert data merged with a distilled set (`data.merged_id`):
    its own model directory beside `tag` (that of --set), named by the distilled set's key and its
    number of pairs, so the default model is left alone and a grown set trains a model of its own."""
    from fsdbench.data.dataset import Dataset

    extra_id = Dataset.extra_in_id(data.id)
    if not extra_id:
        return tag
    key, pairs = extra_id.split(":")[0].rsplit("-", 1)[-1], Dataset.contexts_in_id(extra_id)
    return "-".join(t for t in (tag, f"distilled-{key}-{pairs}pairs") if t)


def collision_cost(env, train_config):
    """The training setting's cost of the training loop's collision term (None when it has none):
    the guidance cost (collision and workspace hinge) with the term's margin."""
    if not train_config.collision_weight:
        return None
    from fsdbench.diffusion.guidance import TrajectoryCost

    return TrajectoryCost(env, "train", train_config.collision_margin)


def training_meta(method: str, env_name: str, data, N: int, profile: str, **extra) -> dict:
    """The provenance every learned planner's checkpoint carries."""
    from fsdbench.runtime import git_commit, package_versions

    return {"name": f"{method} {env_name}", "env": env_name, "method": method, "dataset_id": data.id,
            "dataset_dir": str(data.root), "train_N": int(N), "commit": git_commit(),
            "versions": package_versions(), "profile": profile, **extra}


def curve_hook(planner_cls, env, train_config):
    """The learning-curve hook (validation queries) when `eval_every` is set, else None."""
    if not train_config.eval_every:
        return None
    from fsdbench.evaluation.curves import validation_hook

    return validation_hook(planner_cls, env)
