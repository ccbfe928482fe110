"""Session 35 probe: where the compiled training step of a candidate simple2d recipe spends its
time (torch.profiler, 2 threads, batch 128, N=64; the step of `fsdbench bench`).

    python results/probes/session35/step_profile.py "width 64, ff 64"
"""

import sys

import torch

from fsdbench.diffusion.ema import EMA
from fsdbench.diffusion.training import TrainConfig, make_optimizer, prepare_model, train_step
from fsdbench.registry import get_env
from fsdbench.runtime import torch_setup
from planners.fsdmp import FSDMPPlanner

sys.path.insert(0, "results/probes/session35")
from step_candidates import CANDIDATES  # noqa: E402

if __name__ == "__main__":
    torch_setup()
    name = sys.argv[1]
    FSDMPPlanner.profile_env_recipes = {"cpu": {"simple2d": {"model": CANDIDATES[name]}}}
    model, batch = FSDMPPlanner.bench_model(get_env("simple2d"), 128, 64)
    cfg = TrainConfig(compile=True, precision="fp32")
    opt = make_optimizer(model, cfg)
    ema = EMA(model, cfg.ema_decay, warmup=0)
    prepare_model(model, cfg)
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        train_step(model, opt, ema, batch, g, cfg.grad_clip, step=1)
    with torch.profiler.profile() as prof:
        for _ in range(10):
            train_step(model, opt, ema, batch, g, cfg.grad_clip, step=1)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=30))
