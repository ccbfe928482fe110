"""Session 35 probe: planning time of 100 simple2d samples for two FSD-MP checkpoints, interleaved
(the same query and the calls of `fsdbench bench`'s `planning_times`: one untimed warm-up call of
one sample per (setting, N), then the median of 3 timed calls, 1 at N=1024), both models in each
round so that the host's drift falls on both alike.

    python results/probes/session35/planning_times.py runs/models/fsdmp/simple2d \
        runs/models/fsdmp/simple2d-set-fourier_features64-width64
"""

import sys
import time
from pathlib import Path

from fsdbench.evaluation import queries
from fsdbench.planner import Problem
from fsdbench.registry import get_env, get_planner_class
from fsdbench.runtime import torch_setup

if __name__ == "__main__":
    torch_setup()
    env = get_env("simple2d")
    cls = get_planner_class("fsdmp")
    planners = {d: cls(env, checkpoint=Path(d) / "last.pt") for d in sys.argv[1:]}
    s, g = queries.load(env, "val", 1)
    print("| model | setting | N | seconds (runs) |\n|---|---|---|---|")
    for guided, setting in ((False, "train"), (True, "extra")):
        for N in (64, 128, 256, 1024):
            pr = Problem(env, setting, s[0], g[0])
            for d, planner in planners.items():
                planner.plan(pr, 1, N, guided)
                runs = []
                for _ in range(1 if N >= 1024 else 3):
                    t = time.perf_counter()
                    planner.plan(pr, 100, N, guided)
                    runs.append(time.perf_counter() - t)
                print(f"| {Path(d).name} | {setting}{', guided' if guided else ''} | {N} | "
                      f"{sorted(runs)[len(runs) // 2]:.2f} ({', '.join(f'{r:.2f}' for r in runs)}) |", flush=True)
