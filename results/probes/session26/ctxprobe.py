"""Prior-only valid rate of one model on the start-goal pairs of its own training contexts and of its
held-out contexts (N=64, the training setting).

usage: FSDBENCH_HOME=WORKDIR python ctxprobe.py ENV METHOD_SPEC N_CONTEXTS SAMPLES
"""

import sys
from collections import Counter

import numpy as np

from fsdbench.geometry.validity import ValidityChecker
from fsdbench.planner import Problem
from fsdbench.registry import get_env, make_planner

env_name, spec, n_contexts, n_samples = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
env = get_env(env_name)
planner = make_planner(spec, env)
data, held_out = planner.training_split()
checker = ValidityChecker(env, "train")
val_ids = np.unique(data.context[held_out])
train_ids = [c for c in np.unique(data.context) if c not in set(val_ids)]
print(f"step {planner.checkpoint_info['step']}: {len(train_ids)} training, {len(val_ids)} held-out contexts")
for name, ids in (("training", train_ids[:n_contexts]), ("held-out", list(val_ids)[:n_contexts])):
    frac, reasons = [], Counter()
    for c in ids:
        i = np.flatnonzero(data.context == c)[0]
        res = checker.check(planner.plan(Problem(env, "train", data.start[i], data.goal[i]), n_samples, 64))
        frac.append(res.valid.mean())
        reasons.update(res.reason)
    print(f"{name}: {100 * np.mean(frac):.1f} % valid over {len(ids)} contexts x {n_samples}; per context "
          f"{np.round(100 * np.array(frac)).astype(int).tolist()}; {dict(reasons)}")
