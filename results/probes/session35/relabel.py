"""Rename simple2d's FSD-MP rows of a per-query CSV to the labels that rebuild them under session
35's simple2d recipe (`collision_loss=10, fourier_features=64` at the paper's width 64, 30k steps;
`FSDMPPlanner.profile_env_recipes`), as session 34's relabel.py did for its recipes: a label names
the `--set` overrides on top of the defaults, so when the defaults move, earlier labels move with
them. Rows are unchanged but for `method`; the new recipe's own probe rows become `fsdmp`.

usage: python relabel.py results/per_query.csv
"""

import sys

import pandas as pd

RENAME = {
    "fsdmp": "fsdmp@set-fourier_features128-width128",  # session 34's recipe (width 128)
    "fsdmp@set-collision_loss0": "fsdmp@set-collision_loss0-fourier_features128-width128",
    "fsdmp@set-collision_loss0-width64": "fsdmp@set-collision_loss0-fourier_features128",  # the paper's loss
    "fsdmp@set-collision_loss1-width64": "fsdmp@set-collision_loss1-fourier_features128",
    "fsdmp@set-collision_loss_margin0.04-width64": "fsdmp@set-collision_loss_margin0.04-fourier_features128",
    "fsdmp@set-collision_loss_rollout0.2-width64": "fsdmp@set-collision_loss_rollout0.2-fourier_features128",
    "fsdmp@set-width64": "fsdmp@set-fourier_features128",
    # this session's probe of the recipe, 30k steps, the committed code: the new default
    "fsdmp@set-fourier_features64-width64": "fsdmp",
}

path = sys.argv[1]
rows = pd.read_csv(path, dtype=str, keep_default_na=False)
mine = rows.env == "simple2d"
old = rows.loc[mine, "method"]
rows.loc[mine, "method"] = old.map(lambda m: RENAME.get(m, m))
for before, n in old[old.isin(list(RENAME))].value_counts().sort_index().items():
    print(f"simple2d: {before} -> {RENAME[before]} ({n} rows)")
rows.to_csv(path, index=False, lineterminator="\n")
