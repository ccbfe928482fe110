"""Session 35 probe: the training step (fsdbench bench's `training_step`, batch 128, N=64, 2 threads)
of candidate simple2d cpu recipes, to find the cheapest model settings to train for issue 4's bars.

    python results/probes/session35/step_candidates.py > results/probes/session35/step_candidates.md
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

if __name__ == "__main__":
    torch_setup()
    names = sys.argv[1:] or list(CANDIDATES)
    print(f"GEMM peak {gemm_peak_gflops():.1f} GFLOP/s\n")
    print("| candidate | params | step (ms) | GFLOP/s |\n|---|---|---|---|")
    for name in names:
        FSDMPPlanner.profile_env_recipes = {"cpu": {"simple2d": {"model": CANDIDATES[name]}}}
        r = training_step("fsdmp", "simple2d", repeats=30)
        print(f"| {name} | {r['params']:,} | {r['step_ms']:.1f} | {r['gflops']:.1f} |", flush=True)
        print(json.dumps({"candidate": name, **r}), file=sys.stderr)
