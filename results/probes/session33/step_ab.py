"""Interleaved training-step timing of FSD-MP under several (precision, compiled|eager) settings in
one process (15 rounds x 3 steps of each), so that a noisy host's drift hits every setting alike
(RESULTS.md item 38).

usage: python step_ab.py ENV fp32-c bf16-c fp32-e bf16-e   (c: compiled, e: eager)
"""

import statistics
import sys
import time

from fsdbench.runtime import torch_setup

torch = torch_setup()

from fsdbench.diffusion.ema import EMA  # noqa: E402  (after torch_setup, as the CLI does)
from fsdbench.diffusion.training import TrainConfig, make_optimizer, prepare_model, train_step  # noqa: E402
from fsdbench.registry import get_env, get_planner_class  # noqa: E402

env = get_env(sys.argv[1])
cls = get_planner_class("fsdmp")
steps, times = {}, {}
for mode in sys.argv[2:]:
    precision, how = mode.split("-")
    torch.manual_seed(0)
    model, batch = cls.bench_model(env, 128, 64)
    cfg = TrainConfig(compile=how == "c", precision=precision)
    opt, ema = make_optimizer(model, cfg), EMA(model, cfg.ema_decay, warmup=0)
    prepare_model(model, cfg)
    gen = torch.Generator().manual_seed(0)

    def step(model=model, opt=opt, ema=ema, batch=batch, gen=gen, clip=cfg.grad_clip):
        train_step(model, opt, ema, batch, gen, clip, 1)

    for _ in range(3):  # warm-up (and the compile)
        step()
    steps[mode], times[mode] = step, []
for _ in range(15):
    for mode, step in steps.items():
        for _ in range(3):
            t = time.perf_counter()
            step()
            times[mode].append(time.perf_counter() - t)
for mode, ts in times.items():
    ts.sort()
    print(f"{env.name} {mode}: median {1000 * statistics.median(ts):.1f} ms, "
          f"10th percentile {1000 * ts[len(ts) // 10]:.1f} ms")
