"""Per-query metrics (resolution-invariant where it matters) and interval estimates."""

from __future__ import annotations

import math

import numpy as np


def path_lengths(trajs: np.ndarray) -> np.ndarray:
    """C-space length of each piecewise-linear path [B] (converges as N grows)."""
    return np.linalg.norm(np.diff(trajs, axis=1), axis=-1).sum(axis=1)


def smoothness(trajs: np.ndarray) -> np.ndarray:
    """∫₀¹ ‖ẍ(τ)‖² dτ by central differences on the τ grid [B] (an integral, not a sum over waypoints)."""
    N = trajs.shape[1]
    if N < 3:
        return np.zeros(len(trajs))
    h = 1.0 / (N - 1)
    acc = (trajs[:, 2:] - 2 * trajs[:, 1:-1] + trajs[:, :-2]) / h ** 2
    return (np.linalg.norm(acc, axis=-1) ** 2).sum(axis=1) * h


def diversity(trajs: np.ndarray, grid: int = 64) -> float:
    """Mean pairwise L2([0,1]) distance between trajectories, on a common grid of `grid` points."""
    if len(trajs) < 2:
        return 0.0
    from fsdbench.data.resample import resample

    x = resample(trajs, grid) if trajs.shape[1] != grid else trajs
    flat = x.reshape(len(x), -1)
    sq = (flat ** 2).sum(1)
    d2 = np.clip(sq[:, None] + sq[None, :] - 2 * flat @ flat.T, 0, None) / grid
    iu = np.triu_indices(len(x), 1)
    return float(np.sqrt(d2[iu]).mean())


def query_metrics(trajs: np.ndarray, result) -> dict:
    """Metrics of one query's samples given the validity CheckResult."""
    valid = result.valid
    v = trajs[valid]
    lengths = path_lengths(v) if len(v) else np.array([])
    smooth = smoothness(v) if len(v) else np.array([])
    return {
        "samples": int(len(valid)),
        "n_valid": int(valid.sum()),
        "success": float(valid.any()),
        "valid": float(valid.mean()),
        "collision_intensity": float(result.n_colliding.sum() / max(1, result.n_checked.sum())),
        "path_length_mean": float(lengths.mean()) if len(v) else math.nan,
        "path_length_best": float(lengths.min()) if len(v) else math.nan,
        "smoothness_mean": float(smooth.mean()) if len(v) else math.nan,
        "diversity": diversity(v) if len(v) >= 2 else math.nan,
    }


def wilson_interval(successes: float, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1 + z ** 2 / n
    centre = (p + z ** 2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z ** 2 / (4 * n ** 2)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def bootstrap_interval(values: np.ndarray, reps: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95% percentile bootstrap interval of the mean over queries."""
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(reps, len(values)))].mean(axis=1)
    return (float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5)))
