"""The one training loop shared by every learned planner (FSD-MP and variants, MPD, MPD-Spline).

A method is an nn.Module with `loss(**batch, generator=...) -> scalar` and `init_args`. The loop
owns AdamW, EMA, gradient clipping, a warm-up + cosine learning rate, periodic checkpoints, a
held-out validation loss and an optional evaluation hook (learning curves).

Resumability: the batch indices and all noise of step k come from a generator seeded by
(seed, k), so a run resumed from a checkpoint makes exactly the steps an uninterrupted run makes.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from fsdbench.device import randint
from fsdbench.diffusion.checkpoint import class_path, load_checkpoint, save_checkpoint
from fsdbench.diffusion.ema import EMA
from fsdbench.errors import UserError


@dataclass(frozen=True)
class TrainConfig:
    profile: str = "cpu"
    steps: int = 20_000
    # batch, learning rate and weight decay: probes on simple2d (docs/decisions.md: training-optimizer)
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 200
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    ema_warmup: int = 200
    checkpoint_every: int = 1000
    # also checkpoint when this much wall time has passed since the last one, so an interrupted
    # slow run (a loaded machine, a U-Net at 1 s per step) loses minutes, not 1000 steps
    checkpoint_seconds: float = 300.0
    val_every: int = 500
    eval_every: int = 0  # evaluation hook period (0 = off)
    seed: int = 0
    # torch.compile the training-time network evaluation of models that offer it
    # (`compile_training`; FSD-MP and its variants): the same function, faster steps, for a
    # one-off compile of 10-60 s (docs/decisions.md: training-compile). Off in the smoke profile,
    # whose whole run is shorter than the compile.
    compile: bool = True
    # "fp32" | "bf16" | "auto": the precision of the network's matrix products in training steps
    # of models that offer it (`set_training_precision`; FSD-MP and its variants). "auto" is bf16
    # where the CPU multiplies bfloat16 natively (AVX-512 BF16 or AMX: 2-3x the float32 GEMM rate),
    # float32 elsewhere (emulated bfloat16 would be slower). See `resolve_precision`
    # (docs/decisions.md: training-precision).
    precision: str = "auto"
    # a training budget in TFLOP (forward + backward of the real batch shapes, counted by
    # `step_flops`): sets `steps` to ceil(budget / FLOPs per step) when the run starts
    budget_tflop: float | None = None
    # also keep the checkpoint of every K-th step as step-<K>.pt beside last.pt (0: only last.pt),
    # so that a learning curve can pick the released model
    keep_every: int = 0
    # collision term of the training loss, for any model whose `loss(..., estimate=True)` returns its
    # clean estimate x̂₀ (`X0Estimate`): weight × the training setting's guidance cost (collision and
    # workspace hinge with `collision_margin`, a mean over waypoints) of x̂₀, for the samples whose
    # diffusion time t < `collision_tmax` (at high noise x̂₀ is a blurred mean of routes and may
    # rightly cross an obstacle). 0 = the method's own objective (docs/decisions.md: fsdmp-cl-weight).
    collision_weight: float = 0.0
    collision_margin: float = 0.02
    collision_tmax: float = 0.3

    @classmethod
    def for_profile(cls, profile: str, **overrides) -> TrainConfig:
        from fsdbench.config import apply_overrides, check_profile

        check_profile(profile)
        base = {
            "smoke": dict(steps=60, batch_size=32, checkpoint_every=30, val_every=30, warmup=10, ema_warmup=10,
                          compile=False),
            "cpu": dict(steps=20_000),
            "paper": dict(steps=100_000),
        }[profile]
        cfg = cls(profile=profile, **base)
        return apply_overrides(cfg, **overrides)


@dataclass(frozen=True)
class X0Estimate:
    """A training step's clean estimates: each sample's diffusion time t ∈ [0, 1] (1 = pure noise)
    and `positions(mask)`, the robot trajectories [n, N, dof] of x̂₀ for the masked samples (only
    those are formed: the Panda's need kinematics)."""

    t: torch.Tensor
    positions: Callable[[torch.Tensor], torch.Tensor]


def collision_term(estimate: X0Estimate, cost: Callable[[torch.Tensor], torch.Tensor], cfg: TrainConfig):
    """`cfg.collision_weight` × the summed cost of the low-noise x̂₀, over the whole batch."""
    low = estimate.t < cfg.collision_tmax
    if not bool(low.any()):
        return estimate.t.new_zeros(())
    return cfg.collision_weight * cost(estimate.positions(low)).sum() / len(estimate.t)


def step_loss(model, batch: dict, generator, cfg: TrainConfig | None = None, cost=None) -> torch.Tensor:
    """One training batch's loss: the model's objective, plus the collision term where `cfg` has one."""
    if cfg is None or not cfg.collision_weight:
        return model.loss(**batch, generator=generator)
    if cost is None:
        raise UserError("the collision term needs the training setting's cost; train through the planner")
    loss, estimate = model.loss(**batch, generator=generator, estimate=True)
    return loss + collision_term(estimate, cost, cfg)


def step_flops(model, batch: dict, cfg: TrainConfig | None = None, cost=None) -> int:
    """FLOPs of one training step's forward and backward pass on `batch` (torch's FlopCounterMode:
    matrix products and convolutions), counted eager: compiled kernels hide their ops; with the
    collision term where `cfg` has one (`step_loss`)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        step_loss(model, batch, torch.Generator().manual_seed(0), cfg, cost).backward()
    model.zero_grad(set_to_none=True)
    return int(fc.get_total_flops())


def steps_for_budget(budget_tflop: float, flops_per_step: int) -> int:
    if budget_tflop <= 0:
        raise UserError(f"--budget-tflop must be positive, got {budget_tflop:g}")
    return max(1, math.ceil(budget_tflop * 1e12 / flops_per_step))


def length_label(cfg: TrainConfig) -> str:
    """How long a run trains, as its first line says it: a budget's steps are known only once one
    step's FLOPs are counted (`train` prints them)."""
    return f"a {cfg.budget_tflop:g} TFLOP budget" if cfg.budget_tflop is not None else f"{cfg.steps} steps"


def lr_at(cfg: TrainConfig, step: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    p = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p)))


def _batch(data: dict, idx):
    return {k: v[idx] for k, v in data.items()}


def make_optimizer(model, cfg: TrainConfig):
    """AdamW, fused (one kernel over all parameters instead of several small ops per tensor) where
    every parameter is real; the FFT ablation's complex weights take the multi-tensor path."""
    params = list(model.parameters())
    fused = all(p.is_floating_point() for p in params)
    return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=fused, foreach=not fused)


PRECISIONS = ("fp32", "bf16", "auto")


def native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 natively (AVX-512 BF16 or AMX), where "auto" picks bf16."""
    import torch

    return torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()


def resolve_precision(precision: str, model=None) -> str:
    """The precision a training run uses: "auto" is "bf16" on a CPU with native bfloat16 products
    for a model that can use them, else "fp32" (on an accelerator too, until its valid rate under
    bf16 is measured: docs/decisions.md: device-bf16); an explicit "bf16" for a model that cannot
    is an error."""
    if precision not in PRECISIONS:
        raise UserError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    offers = model is None or hasattr(model, "set_training_precision")
    on_cpu = model is None or all(p.device.type == "cpu" for p in model.parameters())
    if precision == "auto":
        return "bf16" if on_cpu and native_bf16() and offers else "fp32"
    if precision == "bf16" and not offers:
        raise UserError(f"{type(model).__name__} trains in float32 only (precision=bf16 is for fsdmp and its variants)")
    return precision


def prepare_model(model, cfg: TrainConfig) -> str:
    """The training-time set-up that `train` and `fsdbench bench` share; after the EMA copy.
    Returns the precision the steps run at."""
    precision = resolve_precision(cfg.precision, model)
    if hasattr(model, "set_training_precision"):
        model.set_training_precision(precision)
    if cfg.compile and hasattr(model, "compile_training"):
        model.compile_training()
    return precision


def train_step(model, opt, ema: EMA, batch: dict, generator, grad_clip: float, step: int,
               cfg: TrainConfig | None = None, cost=None) -> torch.Tensor:
    """One optimisation step (the loss, backward, clipping, AdamW, the EMA update); used by the
    training loop and timed by `fsdbench bench`. `step` counts the steps done after this one; `cfg`
    and `cost`: the collision term (`step_loss`)."""
    loss = step_loss(model, batch, generator, cfg, cost)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip, foreach=True)
    opt.step()
    ema.update(model, step)
    return loss.detach()


def validation_loss(model, data: dict, seed: int, batch_size: int = 256, repeats: int = 4) -> float:
    """Mean loss over the held-out set with fixed noise (comparable across checkpoints)."""
    n = len(next(iter(data.values())))
    if n == 0:
        return float("nan")
    total, count = 0.0, 0
    model.eval()
    with torch.no_grad():
        for r in range(repeats):
            g = torch.Generator().manual_seed(10_000_019 * (seed + 1) + r)
            for i in range(0, n, batch_size):
                b = _batch(data, slice(i, i + batch_size))
                m = len(next(iter(b.values())))
                total += float(model.loss(**b, generator=g)) * m
                count += m
    model.train()
    return total / count


def train(model, train_data: dict, val_data: dict, cfg: TrainConfig, run_dir: Path, meta: dict,
          console=None, progress: bool = True,
          eval_hook: Callable[[int, torch.nn.Module], dict] | None = None,
          stop_at_step: int | None = None, time_budget: float | None = None,
          collision_cost: Callable[[torch.Tensor], torch.Tensor] | None = None) -> Path:
    """Train (or resume) `model`; checkpoints go to run_dir/last.pt. Returns the checkpoint path.

    `stop_at_step` / `time_budget` (seconds of this call) end the call early with a checkpoint; the
    schedule still refers to `cfg.steps`, so re-running the same command continues exactly.
    `collision_cost`: the training setting's cost of the collision term (`cfg.collision_weight`;
    see `learned.collision_cost`). The validation loss is the model's own objective."""
    if cfg.collision_weight and collision_cost is None:
        raise UserError("the collision term needs the training setting's cost; train through the planner")
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / "last.pt"
    log_path = run_dir / "log.jsonl"
    n = len(next(iter(train_data.values())))
    if n == 0:
        raise UserError("the training set is empty")
    old = load_checkpoint(ckpt_path) if ckpt_path.exists() else None
    # the compute of one step, counted on the eager model before any compile (a checkpoint keeps it,
    # so a resumed run reports the same budget)
    flops_per_step = (old or {}).get("flops_per_step") or step_flops(
        model, _batch(train_data, randint(0, n, (cfg.batch_size,), torch.Generator().manual_seed(0))),
        cfg, collision_cost)
    if cfg.budget_tflop is not None:
        cfg = replace(cfg, steps=steps_for_budget(cfg.budget_tflop, flops_per_step))
        if console:
            console.print(f"budget {cfg.budget_tflop:g} TFLOP at {flops_per_step / 1e9:.2f} GFLOP per step: "
                          f"{cfg.steps:,} steps")
    from fsdbench.shipped import host_cpu

    host = host_cpu()
    # the device the steps ran on: the model's (`fsdbench.device`; minutes compare only on one device)
    device = next(model.parameters()).device
    train_device = torch.cuda.get_device_name(device) if device.type == "cuda" else device.type
    opt = make_optimizer(model, cfg)
    ema = EMA(model, cfg.ema_decay, cfg.ema_warmup)
    precision = history = prepare_model(model, cfg)  # history: every precision the checkpoint has seen
    if console and precision != "fp32":
        console.print(f"training steps run the network's products in {precision} (`--set precision=fp32`: float32)")
    if console and getattr(model, "training_compiled", False):
        console.print("training steps run through torch.compile: the first one compiles (10-60 s, once "
                      "per process; `--set compile=false` runs eager)")
    step = 0
    wall = 0.0
    if old is not None:
        ck = old
        if ck.get("dataset_id", meta.get("dataset_id")) != meta.get("dataset_id"):
            raise UserError(f"{ckpt_path} was trained on {ck['dataset_id']}, this run's data are "
                            f"{meta['dataset_id']}; remove it or use another --workdir")
        if ck.get("model_class") != class_path(model) or ck.get("init_args") != model.init_args:
            raise UserError(f"{ckpt_path} belongs to a different model configuration; "
                            f"remove it or use another --workdir")
        ck_seed = ck.get("train_config", {}).get("seed", cfg.seed)
        if ck_seed != cfg.seed:  # resuming would splice two runs' noise streams into one model
            raise UserError(f"{ckpt_path} was trained with seed {ck_seed}, this run asks for seed {cfg.seed}; "
                            f"remove it or use another --workdir")
        ck_steps = ck.get("train_config", {}).get("steps", cfg.steps)
        if console and ck_steps != cfg.steps and ck["step"] < cfg.steps:
            # allowed (extending a run is how a budget is raised), but the cosine schedule jumps
            console.print(f"[yellow]note:[/] {ckpt_path} was trained to step {ck['step']} of a "
                          f"{ck_steps}-step schedule; it goes on under this run's {cfg.steps}-step schedule "
                          f"(learning rate {lr_at(cfg, ck['step']):.2g} at step {ck['step']}, "
                          f"{lr_at(replace(cfg, steps=ck_steps), ck['step']):.2g} under the old one); "
                          f"a fresh {cfg.steps}-step run needs another --workdir")
        model.load_state_dict(ck["state_dict"])
        ema.load_state_dict(ck["ema_state_dict"])
        opt.load_state_dict(ck["optimizer"])
        step, wall = ck["step"], ck.get("train_seconds", 0.0)
        history = ck.get("training_precision", "fp32")  # checkpoints before the option trained float32
        if precision not in history.split("+"):  # a resume on a CPU that "auto" resolves otherwise
            if console:
                console.print(f"[yellow]note:[/] {ckpt_path} trained at {history} so far; this run goes on at {precision}")
            history = f"{history}+{precision}"
    _drop_log_after(log_path, step)  # records of an interrupted run past its last checkpoint (or all)

    def checkpoint(val: float | None):
        save_checkpoint(ckpt_path, {
            "model_class": class_path(model), "init_args": model.init_args,
            "state_dict": model.state_dict(), "ema_state_dict": ema.state_dict(),
            "optimizer": opt.state_dict(), "step": step, "train_config": asdict(cfg),
            "train_seconds": wall, "val_loss": val, "training_precision": history,
            "flops_per_step": flops_per_step, "train_flops": flops_per_step * step, "host_cpu": host,
            "train_device": train_device, **meta,
        })
        if cfg.keep_every and step % cfg.keep_every == 0:
            import shutil

            shutil.copyfile(ckpt_path, run_dir / f"step-{step}.pt")

    def log(rec: dict):
        with open(log_path, "a") as f:
            f.write(json.dumps(rec) + "\n")

    from fsdbench.runtime import progress_bar

    model.train()
    ema_loss, val = None, None
    with progress_bar(console, progress, "loss {task.fields[loss]}", "val {task.fields[val]}",
                      "{task.fields[rate]} steps/s") as bar:
        task = bar.add_task(meta.get("name", "train"), total=cfg.steps, completed=step, loss="-", val="-", rate="-")
        # the rate counts training steps only (`wall`), not validation, learning-curve evaluations
        # or checkpoints, which made it read 0.1 steps/s after a long evaluation
        t_last, s_last, wall_last = time.perf_counter(), step, wall
        t_call = t_ckpt = time.perf_counter()
        while step < cfg.steps:
            if (stop_at_step is not None and step >= stop_at_step) or \
                    (time_budget is not None and time.perf_counter() - t_call > time_budget):
                checkpoint(val)
                break
            t0 = time.perf_counter()
            g = torch.Generator().manual_seed(1_000_003 * (cfg.seed + 1) + step)
            idx = randint(0, n, (cfg.batch_size,), g)
            for group in opt.param_groups:
                group["lr"] = lr_at(cfg, step)
            loss = train_step(model, opt, ema, _batch(train_data, idx), g, cfg.grad_clip, step + 1, cfg,
                              collision_cost)
            step += 1
            wall += time.perf_counter() - t0
            lv = float(loss)
            ema_loss = lv if ema_loss is None else 0.98 * ema_loss + 0.02 * lv
            rec = None
            if step % cfg.val_every == 0 or step == cfg.steps:
                val = validation_loss(ema.model, val_data, cfg.seed)
                rec = {"step": step, "loss": ema_loss, "val_loss": val, "train_seconds": wall,
                       "flops": flops_per_step * step, "precision": precision}
            if eval_hook is not None and cfg.eval_every and (step % cfg.eval_every == 0 or step == cfg.steps):
                rec = dict(rec or {"step": step, "loss": ema_loss, "train_seconds": wall, "flops": flops_per_step * step})
                rec.update(eval_hook(step, ema.model))
            if rec:
                log(rec)
            now = time.perf_counter()
            if (step % cfg.checkpoint_every == 0 or step == cfg.steps or now - t_ckpt >= cfg.checkpoint_seconds
                    or (cfg.keep_every and step % cfg.keep_every == 0)):
                checkpoint(val)
                t_ckpt = now
            if now - t_last > 1.0 or step == cfg.steps:
                bar.update(task, completed=step, loss=f"{ema_loss:.4f}",
                           val="-" if val is None else f"{val:.4f}",
                           rate=f"{(step - s_last) / max(wall - wall_last, 1e-9):.1f}")
                t_last, s_last, wall_last = now, step, wall
    return ckpt_path


def _drop_log_after(log_path: Path, step: int) -> None:
    """Keep only the log records up to `step` (the checkpoint a run resumes from)."""
    if not log_path.exists():
        return
    lines = log_path.read_text().splitlines()
    kept = [line for line in lines if line.strip() and json.loads(line).get("step", 0) <= step]
    if len(kept) != len(lines):
        from fsdbench.data.storage import atomic_write_bytes

        atomic_write_bytes(log_path, "".join(line + "\n" for line in kept).encode())


def load_model(ckpt: dict, ema: bool = True):
    """Rebuild a model from a checkpoint's class path and init arguments."""
    from fsdbench.diffusion.checkpoint import build_from_path

    model = build_from_path(ckpt["model_class"], ckpt["init_args"])
    model.load_state_dict(ckpt["ema_state_dict"] if ema else ckpt["state_dict"])
    model.eval()
    return model
