"""`fsdbench demo`: the main job at its smallest profile (what `make demo` runs), then the shipped
FSD-MP models planning real queries."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

#: the shipped models the demo plans with, its queries (reference set, train setting) and samples
SHOWCASE_ENVS = ("simple2d", "warehouse")
SHOWCASE_QUERIES, SHOWCASE_SAMPLES, SHOWCASE_N = 5, 20, (64, 1024)


def run(console) -> None:
    from fsdbench.runtime import workdir

    steps = [
        ["envs"],
        ["planners"],
        ["show", "--env", "dense2d", "--setting", "extra", "--out", str(workdir() / "figures" / "dense2d-extra.png")],
        ["reproduce", "--profile", "smoke", "--env", "simple2d", "--workers", "2"],
    ]
    t0 = time.time()
    for args in steps:
        console.rule("fsdbench " + " ".join(args))
        proc = subprocess.run([sys.executable, "-m", "fsdbench.cli", *args])
        if proc.returncode != 0:
            raise SystemExit(proc.returncode)
    console.rule("the shipped FSD-MP models")
    showcase(console, workdir() / "figures")
    console.print(f"demo finished in {time.time() - t0:.1f} s; `fsdbench table --workdir {workdir()}` prints the "
                  "smoke run's tables again, `fsdbench table` the released ones (results/per_query.csv)")


def showcase(console, figures: Path) -> None:
    """Plan with the shipped fsdmp models (not the smoke ones): prior valid rate on the first
    reference queries of the train setting at N=64 and N=1024, and the cross-resolution figure."""
    from rich.table import Table

    from fsdbench import shipped
    from fsdbench.evaluation import queries
    from fsdbench.evaluation.plots import cross_resolution_figure
    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.planner import Problem
    from fsdbench.registry import get_env, get_planner_class

    table = Table(title=f"shipped fsdmp, prior only: valid samples on {SHOWCASE_QUERIES} reference queries "
                        f"x {SHOWCASE_SAMPLES} samples (train setting)")
    for col in ("env", "model", *(f"N={N}" for N in SHOWCASE_N), "planning s (N=1024)"):
        table.add_column(col)
    cls = get_planner_class("fsdmp")
    for env_name in SHOWCASE_ENVS:
        path = shipped.model_path("fsdmp", env_name)
        if not (path / shipped.MANIFEST).exists():
            console.print(f"no shipped fsdmp model for {env_name} ({path}); skipped")
            continue
        env = get_env(env_name)
        planner = cls(env, checkpoint=path)
        starts, goals = queries.load(env, "eval", 120)
        index = queries.set_indices(env, "train", 120)[:SHOWCASE_QUERIES]
        checker = ValidityChecker(env, "train")
        cells, seconds = [], 0.0
        for N in SHOWCASE_N:
            valid = 0
            for q in index:
                t = time.perf_counter()
                trajs = planner.plan(Problem(env, "train", starts[q], goals[q]), SHOWCASE_SAMPLES, N)
                seconds += (time.perf_counter() - t) if N == SHOWCASE_N[-1] else 0.0
                valid += int(checker.check(trajs).valid.sum())
            cells.append(f"{100 * valid / (len(index) * SHOWCASE_SAMPLES):.1f} %")
        table.add_row(env_name, f"{path} ({planner._ckpt['sha256'][:12]})", *cells, f"{seconds / len(index):.2f}")
        if env.robot.dof == 2:
            figures.mkdir(parents=True, exist_ok=True)
            out = figures / f"cross_resolution_{env_name}.png"
            cross_resolution_figure(planner, env, "extra", starts[index[0]], goals[index[0]],
                                    query=int(index[0])).savefig(out, dpi=110)
            console.print(f"wrote {out}")
    console.print(table)
