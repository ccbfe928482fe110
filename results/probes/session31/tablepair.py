"""Paired difference B − A of two methods' valid rates over the queries both have in one Table I
cell of a results store (per-query CSV), with a 95 % bootstrap interval over queries.

usage: python tablepair.py PER_QUERY.csv ENV SETTING N METHOD_A METHOD_B
"""

import sys

import numpy as np
import pandas as pd

path, env, setting, N, a, b = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5], sys.argv[6]
rows = pd.read_csv(path)
cell = rows[(rows.env == env) & (rows.setting == setting) & (rows.N == N)]
va, vb = (cell[cell.method == m].set_index("query").valid for m in (a, b))
shared = va.index.intersection(vb.index).sort_values()
d = (vb[shared] - va[shared]).to_numpy()
rng = np.random.default_rng(0)
lo, hi = np.percentile([d[rng.integers(0, len(d), len(d))].mean() for _ in range(10_000)], [2.5, 97.5])
print(f"{env} {setting} N={N}, {len(shared)} queries: {a} {100 * va[shared].mean():.1f} -> {b} "
      f"{100 * vb[shared].mean():.1f} %: {100 * d.mean():+.1f} ({100 * lo:+.1f} to {100 * hi:+.1f}); "
      f"{(d > 0).sum()} queries up, {(d < 0).sum()} down")
