"""Path augmentation: every segment of a valid path, and the path run backwards, is a valid path
between its own ends.

A trajectory is a function of τ, so the segment τ ∈ [a, b] re-parameterised to [0, 1] is evaluated
exactly by the dataset's cubic interpolant at N points. Segments add start–goal pairs everywhere
along the expert paths, which teaches the model where the free space is far beyond the dataset's
few hundred contexts.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline


def segments(trajs: np.ndarray, per_trajectory: int, min_fraction: float, rng: np.random.Generator,
             n: int | None = None) -> np.ndarray:
    """`per_trajectory` random segments of every trajectory [B, M, dof] → [B * per_trajectory, n, dof].

    Segment lengths are uniform in [min_fraction, 1] of the τ range; the start is uniform among the
    positions that fit.
    """
    B, M, _ = trajs.shape
    n = n or M
    if per_trajectory < 1:
        return np.zeros((0, n, trajs.shape[2]), dtype=trajs.dtype)
    # the cubic pieces of every trajectory (coefficients [4, M-1, B, dof]), evaluated per row
    c = CubicSpline(np.linspace(0.0, 1.0, M), trajs, axis=1).c
    length = rng.uniform(min_fraction, 1.0, size=(B, per_trajectory))
    start = rng.uniform(0.0, 1.0, size=(B, per_trajectory)) * (1 - length)
    s = np.linspace(0.0, 1.0, n)
    out = np.empty((B, per_trajectory, n, trajs.shape[2]))
    rows = np.arange(B)[:, None]
    for j in range(per_trajectory):
        tau = start[:, j, None] + length[:, j, None] * s[None, :]  # [B, n]
        piece = np.clip(np.floor(tau * (M - 1)).astype(int), 0, M - 2)
        x = (tau - piece / (M - 1))[..., None]
        cc = c[:, piece, rows]  # [4, B, n, dof]
        out[:, j] = ((cc[0] * x + cc[1]) * x + cc[2]) * x + cc[3]
    return out.reshape(B * per_trajectory, n, -1).astype(trajs.dtype)


def augmented_paths(paths: np.ndarray, reverse: bool, per_trajectory: int, min_fraction: float,
                    rng: np.random.Generator) -> np.ndarray:
    """Extra training paths [M, n, dof] for the paths [B, n, dof] (the originals not included): the
    time-reversed copies x(1 − τ) when `reverse`, then `per_trajectory` segments of every path
    (reversed ones too)."""
    pool = np.concatenate([paths, paths[:, ::-1]]) if reverse else paths
    extra = [pool[len(paths):]]
    if per_trajectory:
        extra.append(segments(pool, per_trajectory, min_fraction, rng))
    return np.ascontiguousarray(np.concatenate(extra))
