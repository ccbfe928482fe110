"""Prior-only valid rate of one model on validation-stream queries Q0..Q1-1 (never the evaluation set),
N=64; saves the per-query valid fractions for paired comparisons (`pair.py`). Trailing KEY=VALUE
pairs set planner options (the sampler's steps, eta, rho, noise_scale; session 32).

usage: FSDBENCH_HOME=WORKDIR python valprobe.py ENV METHOD_SPEC Q0 Q1 SAMPLES OUT.npy [KEY=VALUE ...]
"""

import sys
import time

import numpy as np

from fsdbench.evaluation import queries
from fsdbench.geometry.validity import ValidityChecker
from fsdbench.planner import Problem
from fsdbench.registry import get_env, make_planner

env_name, spec, q0, q1, n_samples, out = sys.argv[1], sys.argv[2], *map(int, sys.argv[3:6]), sys.argv[6]
options = {k: float(v) for k, v in (a.split("=", 1) for a in sys.argv[7:])}
env = get_env(env_name)
planner = make_planner(spec, env, **options)
checker = ValidityChecker(env, "train")
starts, goals = queries.load(env, "val", q1)
t0 = time.time()
frac = np.array([checker.check(planner.plan(Problem(env, "train", starts[i], goals[i]), n_samples, 64)).valid.mean()
                 for i in range(q0, q1)])
np.save(out, frac)
print(f"{spec}{f' {options}' if options else ''} step {planner.checkpoint_info['step']}: {100 * frac.mean():.1f} % valid on validation queries "
      f"{q0}-{q1 - 1} x {n_samples} (success {100 * (frac > 0).mean():.0f} %, queries at 0: {(frac == 0).sum()}); "
      f"{time.time() - t0:.0f} s")
