"""`fsdbench demo`: the main job at its smallest profile, end to end."""

from __future__ import annotations

import subprocess
import sys
import time


def run(console) -> None:
    steps = [
        ["envs"],
        ["planners"],
        ["show", "--env", "dense2d", "--setting", "extra"],
        ["show", "--env", "warehouse", "--setting", "extra"],
    ]
    t0 = time.time()
    for args in steps:
        console.rule("fsdbench " + " ".join(args))
        proc = subprocess.run([sys.executable, "-m", "fsdbench.cli", *args])
        if proc.returncode != 0:
            raise SystemExit(proc.returncode)
    console.print(f"demo finished in {time.time() - t0:.1f} s")
