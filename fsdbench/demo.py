"""`fsdbench demo`: the main job at its smallest profile (what `make demo` runs)."""

from __future__ import annotations

import subprocess
import sys
import time


def run(console) -> None:
    steps = [
        ["envs"],
        ["planners"],
        ["show", "--env", "dense2d", "--setting", "extra", "--out", "runs/demo/figures/dense2d-extra.png"],
        ["reproduce", "--profile", "smoke", "--env", "simple2d", "--workers", "2"],
    ]
    t0 = time.time()
    for args in steps:
        console.rule("fsdbench " + " ".join(args))
        proc = subprocess.run([sys.executable, "-m", "fsdbench.cli", *args])
        if proc.returncode != 0:
            raise SystemExit(proc.returncode)
    console.print(f"demo finished in {time.time() - t0:.1f} s; `fsdbench table --workdir runs/demo` prints its "
                  "tables again, `fsdbench table` the released ones (results/per_query.csv)")
