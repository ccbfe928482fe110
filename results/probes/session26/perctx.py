"""FSD-MP trained on the first P paths of every context of the cpu dataset (a data probe; not a CLI option).
The model lands in WORKDIR/models/fsdmp/ENV-perP.

usage: FSDBENCH_HOME=WORKDIR python perctx.py ENV P STEPS STOP_AT_STEP EVAL_EVERY
"""

import sys
from dataclasses import replace

import numpy as np
from rich.console import Console

import planners.fsdmp as fsdmp
from fsdbench.learned import training_dataset

env_name, paths, steps, stop, every = sys.argv[1], *map(int, sys.argv[2:6])


def first_paths_per_context(name, profile, contexts=None):
    data = training_dataset(name, profile, contexts)
    keep = np.zeros(len(data.context), bool)
    for c in np.unique(data.context):
        keep[np.flatnonzero(data.context == c)[:paths]] = True
    return replace(data, trajs=data.trajs[keep], vels=data.vels[keep], start=data.start[keep],
                   goal=data.goal[keep], context=data.context[keep])


fsdmp.training_dataset = first_paths_per_context
fsdmp.FSDMPPlanner.train(env_name, steps=steps, eval_every=every, stop_at_step=stop, tag=f"per{paths}",
                         console=Console(), progress=False)
