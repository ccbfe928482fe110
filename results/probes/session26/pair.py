"""Paired difference B − A of two `valprobe.py` outputs over the same queries, 95 % bootstrap interval.

usage: python pair.py A.npy B.npy
"""

import sys

import numpy as np

a, b = np.load(sys.argv[1]), np.load(sys.argv[2])
d = b - a
rng = np.random.default_rng(0)
boot = [d[rng.integers(0, len(d), len(d))].mean() for _ in range(10_000)]
lo, hi = np.percentile(boot, [2.5, 97.5])
print(f"{100 * a.mean():.1f} -> {100 * b.mean():.1f} %: {100 * d.mean():+.1f} ({100 * lo:+.1f} to {100 * hi:+.1f}); "
      f"{(d > 0).sum()} queries up, {(d < 0).sum()} down")
