"""Rename simple2d's FSD-MP rows of a per-query CSV to the labels that rebuild them under session
36's simple2d recipe (session 35's, with the collision term on the samples with t < 0.6 instead of
0.3: `collision_loss_tmax = 0.6`; `FSDMPPlanner.profile_env_recipes`), as sessions 34 and 35's
relabel.py did: a label names the `--set` overrides on top of the recipe, so when the recipe moves,
earlier labels move with it. Rows are unchanged but for `method`. Run it before merging the new
recipe's rows (they are `fsdmp` already, and would be renamed too).

usage: python relabel.py results/per_query.csv
"""

import sys

import pandas as pd

RENAME = {
    "fsdmp": "fsdmp@set-collision_loss_tmax0.3",  # session 35's recipe
    "fsdmp@set-collision_loss0-fourier_features128": "fsdmp@set-collision_loss0-collision_loss_tmax0.3-fourier_features128",
    "fsdmp@set-collision_loss0-fourier_features128-width128":
        "fsdmp@set-collision_loss0-collision_loss_tmax0.3-fourier_features128-width128",
    "fsdmp@set-collision_loss1-fourier_features128": "fsdmp@set-collision_loss1-collision_loss_tmax0.3-fourier_features128",
    "fsdmp@set-collision_loss_margin0.04-fourier_features128":
        "fsdmp@set-collision_loss_margin0.04-collision_loss_tmax0.3-fourier_features128",
    "fsdmp@set-collision_loss_rollout0.2-fourier_features128":
        "fsdmp@set-collision_loss_rollout0.2-collision_loss_tmax0.3-fourier_features128",
    "fsdmp@set-fourier_features128": "fsdmp@set-collision_loss_tmax0.3-fourier_features128",
    "fsdmp@set-fourier_features128-width128": "fsdmp@set-collision_loss_tmax0.3-fourier_features128-width128",
}

path = sys.argv[1]
rows = pd.read_csv(path, dtype=str, keep_default_na=False)
mine = rows.env == "simple2d"
old = rows.loc[mine, "method"]
rows.loc[mine, "method"] = old.map(lambda m: RENAME.get(m, m))
for before, n in old[old.isin(list(RENAME))].value_counts().sort_index().items():
    print(f"simple2d: {before} -> {RENAME[before]} ({n} rows)")
rows.to_csv(path, index=False, lineterminator="\n")
