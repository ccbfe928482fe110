"""Rename the point-mass FSD-MP rows of a results store to the labels that rebuild them under session
34's cpu-profile recipes (`FSDMPPlanner.profile_env_recipes`), as session 32 did for the Panda: a
label names the `--set` overrides on top of the defaults, so when the defaults move, the labels of
rows trained before must move with them. Rows are unchanged but for `method`.

usage: python relabel.py results/per_query.csv
"""

import csv
import sys

PAPER_LOSS = {"simple2d": "set-collision_loss0-width64",  # the old defaults
              "dense2d": "set-collision_loss0-collision_loss_rollout0-width64"}
RENAME = {
    "simple2d": {
        "fsdmp": f"fsdmp@{PAPER_LOSS['simple2d']}",
        "fsdmp@set-collision_loss1": "fsdmp@set-collision_loss1-width64",
        "fsdmp@set-collision_loss10": "fsdmp@set-width64",
        "fsdmp@set-collision_loss10-collision_loss_margin0.04": "fsdmp@set-collision_loss_margin0.04-width64",
        "fsdmp@set-collision_loss10-collision_loss_rollout0.2": "fsdmp@set-collision_loss_rollout0.2-width64",
        "fsdmp@set-width128": "fsdmp@set-collision_loss0",
        # the recipe itself, 15k steps, trained by the committed code (session 33): the new default
        "fsdmp@set-collision_loss10-width128": "fsdmp",
    },
    "dense2d": {
        "fsdmp": f"fsdmp@{PAPER_LOSS['dense2d']}",
        "fsdmp-fno": f"fsdmp-fno@{PAPER_LOSS['dense2d']}",
        "fsdmp-white": f"fsdmp-white@{PAPER_LOSS['dense2d']}",
        "fsdmp-unet": f"fsdmp-unet@{PAPER_LOSS['dense2d']}",
        "fsdmp@set-collision_loss10": "fsdmp@set-collision_loss_rollout0-width64",
        "fsdmp@set-collision_loss10-collision_loss_rollout0.2": "fsdmp@set-width64",
        "fsdmp@set-width128": "fsdmp@set-collision_loss0-collision_loss_rollout0",
        "fsdmp@set-clearance_scales0.05_0.2-collision_loss10-collision_loss_rollout0.2":
            "fsdmp@set-clearance_scales0.05_0.2-width64",
        # the recipe's own settings on the reference's 500 contexts and 10k steps (the default is
        # 1,000 contexts, 20k steps; neither is part of a --set label)
        "fsdmp@set-collision_loss10-collision_loss_rollout0.2-width128": "fsdmp@ctx500-steps10k",
    },
}

path = sys.argv[1]
with open(path, newline="") as f:
    reader = csv.DictReader(f)
    fields, rows = reader.fieldnames, list(reader)
counts = {}
for r in rows:
    new = RENAME.get(r["env"], {}).get(r["method"])
    if new:
        counts[(r["env"], r["method"], new)] = counts.get((r["env"], r["method"], new), 0) + 1
        r["method"] = new
with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
for (env, old, new), n in sorted(counts.items()):
    print(f"{env}: {old} -> {new} ({n} rows)")
