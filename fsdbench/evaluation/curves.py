"""Learning curves: valid rate on the validation queries at N=64 and N=1024 during training."""

from __future__ import annotations

import time

import numpy as np

VAL_QUERIES = 20
VAL_SAMPLES = 20
CURVE_N = (64, 1024)


def quick_valid_rate(planner, env, model, starts, goals, N: int, samples: int) -> float:
    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.planner import Problem

    planner._model = model  # evaluate the in-training EMA model
    checker = ValidityChecker(env, "train")
    rates = []
    for s, g in zip(starts, goals, strict=True):
        trajs = planner.plan(Problem(env, "train", s, g), samples, N, guide=False)
        rates.append(checker.check(trajs).valid.mean())
    return float(np.mean(rates))


def validation_hook(planner_cls, env):
    """A training-loop hook: prior-only valid rate on the `val` query set (never the eval set)."""
    from fsdbench.evaluation import queries

    starts, goals = queries.load(env, "val", VAL_QUERIES)
    planner = planner_cls(env)

    def hook(step: int, model) -> dict:
        t = time.perf_counter()
        out = {f"val_valid_N{N}": quick_valid_rate(planner, env, model, starts, goals, N, VAL_SAMPLES)
               for N in CURVE_N}
        out["eval_seconds"] = time.perf_counter() - t
        model.train(False)
        return out

    return hook
