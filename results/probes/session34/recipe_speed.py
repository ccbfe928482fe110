"""Interleaved timing of FSD-MP's training step and guided planning for several model recipes in one
process (rounds alternate between recipes, so a noisy or loaded host hits each alike).

usage: python recipe_speed.py ENV NAME=KEY:VALUE,KEY:VALUE ...   e.g. base= w128cl=width:128,collision_loss:10
"""

import statistics
import sys
import tempfile
import time
from pathlib import Path

from fsdbench.runtime import torch_setup

torch = torch_setup()

from fsdbench.config import _coerce  # noqa: E402
from fsdbench.diffusion.checkpoint import class_path, save_checkpoint  # noqa: E402
from fsdbench.diffusion.ema import EMA  # noqa: E402
from fsdbench.diffusion.function_space import FSDConfig  # noqa: E402
from fsdbench.diffusion.guidance import TrajectoryCost  # noqa: E402
from fsdbench.diffusion.training import TrainConfig, make_optimizer, prepare_model, train_step  # noqa: E402
from fsdbench.evaluation import queries  # noqa: E402
from fsdbench.planner import Problem  # noqa: E402
from fsdbench.registry import get_env, get_planner_class  # noqa: E402

env = get_env(sys.argv[1])
cls = get_planner_class("fsdmp")
defaults = FSDConfig()
tmp = Path(tempfile.mkdtemp())
s, g = queries.load(env, "val", 1)
problem = Problem(env, "extra", s[0], g[0])
steps, plans, times = {}, {}, {}
for spec in sys.argv[2:]:
    name, _, body = spec.partition("=")
    over = {}
    for kv in filter(None, body.split(",")):
        k, v = kv.split(":")
        over[k] = _coerce(v, getattr(defaults, k))
    torch.manual_seed(0)
    cfg = cls.model_config(env.robot_name, **over)
    model = cls.new_model(env, cfg, 64)
    if cfg.collision_loss:
        model.train_cost = TrajectoryCost(env, "train", cfg.collision_loss_margin)
    gen = torch.Generator().manual_seed(0)
    lo, hi = torch.as_tensor(env.robot.q_lower).float(), torch.as_tensor(env.robot.q_upper).float()
    q_s, q_g = (lo + (hi - lo) * torch.rand(128, env.robot.dof, generator=gen) for _ in range(2))
    batch = {"b0": torch.randn(128, cfg.modes, env.robot.dof, generator=gen) * 0.3, "q_s": q_s, "q_g": q_g}
    path = tmp / f"{name}.pt"
    state = model.state_dict()
    save_checkpoint(path, {"model_class": class_path(model), "init_args": model.init_args, "state_dict": state,
                           "ema_state_dict": state, "env": env.name, "step": 0})
    tcfg = TrainConfig()
    opt, ema = make_optimizer(model, tcfg), EMA(model, tcfg.ema_decay, warmup=0)
    prepare_model(model, tcfg)

    def step(model=model, opt=opt, ema=ema, batch=batch, gen=gen):
        train_step(model, opt, ema, batch, gen, 1.0, 1)

    for _ in range(3):
        step()
    planner = cls(env, checkpoint=path)
    for N in (64, 1024):
        planner.plan(problem, 1, N, True)
    steps[name], plans[name], times[name] = step, planner, {"step": [], 64: [], 1024: []}
    print(name, f"{sum(p.numel() for p in model.parameters()):,} parameters", flush=True)
for r in range(int(__import__("os").environ.get("ROUNDS", "6"))):
    for name in steps:
        for _ in range(5):
            t = time.perf_counter()
            steps[name]()
            times[name]["step"].append(time.perf_counter() - t)
        for N in (64, 1024) if r % 2 == 0 else (64,):
            t = time.perf_counter()
            plans[name].plan(problem, 100, N, True)
            times[name][N].append(time.perf_counter() - t)
for name, d in times.items():
    print(f"{env.name} {name}: step median {1000 * statistics.median(d['step']):.1f} ms; guided 100 samples "
          f"N=64 {statistics.median(d[64]):.2f} s, N=1024 {statistics.median(d[1024]):.2f} s", flush=True)
