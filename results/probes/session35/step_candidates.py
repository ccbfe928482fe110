"""Session 35 probe: the training step (fsdbench bench's `training_step`, batch 128, N=64, 2 threads)
of candidate simple2d cpu recipes, to find the cheapest model settings to train for issue 4's bars;
with `--profile NAME`, where that candidate's compiled step spends its time (torch.profiler, 10 steps).

    python results/probes/session35/step_candidates.py [NAME ...] > results/probes/session35/step_candidates.md
    python results/probes/session35/step_candidates.py --profile "width 64, ff 64"
"""

import json
import sys

from fsdbench.evaluation.bench import gemm_peak_gflops, training_step
from fsdbench.runtime import torch_setup
from planners.fsdmp import FSDMPPlanner

CANDIDATES = {
    "recipe (width 128, ff 128)": {"collision_loss": 10.0, "width": 128},
    "width 64, ff 128": {"collision_loss": 10.0, "width": 64},
    "width 64, ff 64": {"collision_loss": 10.0, "width": 64, "fourier_features": 64},
    "width 64, ff 64, rollout 0.2": {"collision_loss": 10.0, "width": 64, "fourier_features": 64,
                                     "collision_loss_rollout": 0.2},
    "width 64, ff 32": {"collision_loss": 10.0, "width": 64, "fourier_features": 32},
    "width 64, ff 64, projection 64": {"collision_loss": 10.0, "width": 64, "fourier_features": 64,
                                       "projection": 64},
    "width 64, ff 64, projection 64, rollout 0.2": {"collision_loss": 10.0, "width": 64, "fourier_features": 64,
                                                    "projection": 64, "collision_loss_rollout": 0.2},
    "width 64, ff 128, no collision term (paper profile)": {"width": 64},
    "width 80, ff 64": {"collision_loss": 10.0, "width": 80, "fourier_features": 64},
    "width 96, ff 64": {"collision_loss": 10.0, "width": 96, "fourier_features": 64},
}



def profile(name: str) -> None:
    """The torch.profiler table of 10 compiled, float32 training steps of candidate `name`."""
    import torch

    from fsdbench.diffusion.ema import EMA
    from fsdbench.diffusion.training import TrainConfig, make_optimizer, prepare_model, train_step
    from fsdbench.registry import get_env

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


if __name__ == "__main__":
    torch_setup()
    if sys.argv[1:2] == ["--profile"]:
        profile(sys.argv[2])
        sys.exit()
    names = sys.argv[1:] or list(CANDIDATES)
    print(f"GEMM peak {gemm_peak_gflops():.1f} GFLOP/s\n")
    print("| candidate | params | step (ms) | GFLOP/s |\n|---|---|---|---|")
    for name in names:
        FSDMPPlanner.profile_env_recipes = {"cpu": {"simple2d": {"model": CANDIDATES[name]}}}
        r = training_step("fsdmp", "simple2d", repeats=30)
        print(f"| {name} | {r['params']:,} | {r['step_ms']:.1f} | {r['gflops']:.1f} |", flush=True)
        print(json.dumps({"candidate": name, **r}), file=sys.stderr)
