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
                  "smoke run's tables again, `fsdbench table --store results/per_query.csv` the released ones")


def showcase(console, figures: Path) -> None:
    """Plan with the shipped fsdmp models (not the smoke ones): prior valid rate on the first
    reference queries of the train setting at N=64 and N=1024, and the cross-resolution figure."""
    from rich.table import Table

    from fsdbench import shipped
    from fsdbench.evaluation.plots import cross_resolution_figure
    from fsdbench.registry import get_env, get_planner_class

    table = Table(title=f"shipped fsdmp, prior only: valid samples on {SHOWCASE_QUERIES} reference queries "
                        f"x {SHOWCASE_SAMPLES} samples (train setting)")
    for col in ("env", "model", *(f"N={N}" for N in SHOWCASE_N), "planning s per query (N=1024)"):
        table.add_column(col)
    for env_name in SHOWCASE_ENVS:
        path = shipped.model_path("fsdmp", env_name)
        if not (path / shipped.MANIFEST).exists():
            console.print(f"no shipped fsdmp model for {env_name} ({path}); skipped")
            continue
        env = get_env(env_name)
        planner = get_planner_class("fsdmp")(env, checkpoint=path)
        counts, seconds = shipped.valid_counts(planner, env, SHOWCASE_QUERIES, SHOWCASE_SAMPLES, SHOWCASE_N)
        rates = [sum(v for k, v in counts.items() if k.endswith(f"_N{N}")) / (SHOWCASE_QUERIES * SHOWCASE_SAMPLES)
                 for N in SHOWCASE_N]
        table.add_row(env_name, f"{path} ({planner.checkpoint_id})", *(f"{100 * r:.1f} %" for r in rates),
                      f"{seconds[SHOWCASE_N[-1]]:.2f}")
        if env.robot.dof == 2:
            from fsdbench.evaluation import queries

            figures.mkdir(parents=True, exist_ok=True)
            index, starts, goals = queries.select(env, "extra", 1)
            out = figures / f"cross_resolution_{env_name}.png"
            cross_resolution_figure(planner, env, "extra", starts[0], goals[0], query=int(index[0])).savefig(out, dpi=110)
            console.print(f"wrote {out}")
    console.print(table)
