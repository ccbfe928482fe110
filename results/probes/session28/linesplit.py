"""Split `valprobe.py` outputs by whether the straight joint-space line from start to goal is valid
(the validity checker, N=64), for the validation queries Q0..Q1-1 and for the dataset's contexts;
with `--table per_query.csv`, also Table I's prior rows (train setting, N=64) on the first 50
evaluation queries (a description of the table, nothing is chosen from it).

usage: FSDBENCH_HOME=WORKDIR python linesplit.py ENV Q0 Q1 [VP.npy ...] [--table per_query.csv]
"""

import sys

import numpy as np
import torch

from fsdbench.data import dataset
from fsdbench.errors import UserError
from fsdbench.evaluation import queries
from fsdbench.geometry.validity import ValidityChecker
from fsdbench.planner import Problem
from fsdbench.registry import get_env, make_planner

args = sys.argv[1:]
table = None
if "--table" in args:
    i = args.index("--table")
    table, args = args[i + 1], args[:i] + args[i + 2:]
env_name, q0, q1, outputs = args[0], int(args[1]), int(args[2]), args[3:]
env = get_env(env_name)
checker = ValidityChecker(env, "train")
line_planner = make_planner("linear", env)


def line_valid(starts: np.ndarray, goals: np.ndarray) -> np.ndarray:
    lines = np.concatenate([line_planner.plan(Problem(env, "train", s, g), 1, 64) for s, g in zip(starts, goals, strict=True)])
    return np.asarray(checker.check(torch.tensor(lines, dtype=torch.float32)).valid)


try:
    data = dataset.load(dataset.find(env_name, "cpu"))
except UserError as exc:  # the queries and the table do not need it
    print(f"no dataset split: {exc}")
else:
    contexts, first = np.unique(data.context, return_index=True)
    ctx_line = line_valid(data.start[first], data.goal[first])
    lengths = np.linalg.norm(np.diff(data.trajs, axis=1), axis=-1).sum(1)
    ratio = lengths / np.linalg.norm(data.goal - data.start, axis=1)
    per_traj = ctx_line[np.searchsorted(contexts, data.context)]
    print(f"dataset {data.id}: straight line valid for {ctx_line.sum()} of {len(contexts)} contexts; expert "
          f"path length / straight distance, median: {np.median(ratio[per_traj]):.3f} there, "
          f"{np.median(ratio[~per_traj]):.3f} elsewhere")
starts, goals = queries.load(env, "val", q1)
v = line_valid(starts[q0:q1], goals[q0:q1])
print(f"validation queries {q0}-{q1 - 1}: straight line valid for {v.sum()} of {len(v)}")
for path in outputs:
    frac = np.load(path)
    print(f"{path}: {100 * frac.mean():.1f} % overall; straight-line queries {100 * frac[v].mean():.1f} %, "
          f"the others {100 * frac[~v].mean():.1f} % (success {100 * (frac[~v] > 0).mean():.0f} %)")
if table:
    import pandas as pd

    starts, goals = queries.load(env, "eval", 50)
    v = line_valid(starts, goals)
    print(f"evaluation queries 0-49: straight line valid for {v.sum()} of 50")
    rows = pd.read_csv(table)
    rows = rows[(rows.env == env_name) & (rows.setting == "train") & (rows.N == 64) & ~rows.guided.astype(bool)
                & (rows["query"] < 50)]
    for method, g in rows.groupby("method"):
        on = v[g["query"].to_numpy()]
        valid = g["valid"].to_numpy()
        print(f"Table I {method} ({len(g)} queries): {100 * valid.mean():.1f} %; straight-line queries "
              f"{100 * valid[on].mean():.1f} % ({on.sum()}), the others {100 * valid[~on].mean():.1f} % ({(~on).sum()})")
