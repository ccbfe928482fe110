"""Prior valid rate of models on a distilled student's own training pairs: the first `PAIRS`
non-held-out expert contexts and distilled pairs of the student's `training_split`, one start-goal
pair each, N=64 (never a validation or evaluation query).

usage: FSDBENCH_HOME=WORKDIR python ownpairs.py ENV STUDENT_SPEC [OTHER_SPEC ...] [--pairs 40] [--samples 20]
"""

import sys

import numpy as np

from fsdbench.data.dataset import Dataset
from fsdbench.geometry.validity import ValidityChecker
from fsdbench.planner import Problem
from fsdbench.registry import get_env, make_planner

args = sys.argv[1:]
opts = {"--pairs": 40, "--samples": 20}
for flag in list(opts):
    if flag in args:
        i = args.index(flag)
        opts[flag], args = int(args[i + 1]), args[:i] + args[i + 2:]
env_name, specs = args[0], args[1:]
env = get_env(env_name)
checker = ValidityChecker(env, "train")
data, held_out = make_planner(specs[0], env).training_split()
n_expert = Dataset.contexts_in_id(data.id)
contexts = np.unique(data.context)
for label, chosen in (("expert", contexts[contexts < n_expert]), ("distilled", contexts[contexts >= n_expert])):
    rows = [np.flatnonzero((data.context == c) & ~held_out) for c in chosen]
    rows = [r[0] for r in rows if len(r)][: opts["--pairs"]]
    for spec in specs:
        planner = make_planner(spec, env)
        frac = np.array([checker.check(planner.plan(Problem(env, "train", data.start[r], data.goal[r]),
                                                    opts["--samples"], 64)).valid.mean() for r in rows])
        print(f"{spec}: {label} training pairs ({len(rows)} x {opts['--samples']}): {100 * frac.mean():.1f} % "
              f"(success {100 * (frac > 0).mean():.0f} %)", flush=True)
