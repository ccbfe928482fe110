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


def splices(paths: np.ndarray, count: int, radius: float, min_cos: float, rng: np.random.Generator,
            candidates_per_try: int = 4) -> np.ndarray:
    """Up to `count` new paths [M, n, dof] spliced from pairs of paths that pass within `radius`
    of each other: path a up to the meeting waypoint, then path b from there on.

    Two expert paths that meet join two start–goal pairs that no single context links, so splices
    add long-range pairs (segments only add shorter ones). The meeting waypoints must head the same
    way (cosine of their tangents ≥ `min_cos`), so a splice does not double back. The time of the
    new path runs at the speeds of its two pieces; it is resampled linearly, so its waypoints lie on
    the two polylines plus the one short junction segment. The caller checks validity.
    """
    from scipy.spatial import cKDTree

    B, n, dof = paths.shape
    if count < 1 or B < 2:
        return np.zeros((0, n, dof), dtype=paths.dtype)
    p = paths.astype(np.float64)
    tangent = p[:, 2:] - p[:, :-2]  # at interior waypoints 1..n-2
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True).clip(1e-12)
    interior = p[:, 1:-1].reshape(-1, dof)
    tree = cKDTree(interior)
    tries = min(len(interior), candidates_per_try * count)
    pick = rng.choice(len(interior), size=tries, replace=False)
    dist, nb = tree.query(interior[pick], k=8, distance_upper_bound=radius)
    out = []
    for q, row_d, row_n in zip(pick, dist, nb, strict=True):
        a, ja = divmod(int(q), n - 2)
        for d, m in zip(row_d, row_n, strict=True):
            if not np.isfinite(d):
                break
            b, jb = divmod(int(m), n - 2)
            if b == a or tangent[a, ja] @ tangent[b, jb] < min_cos:
                continue
            out.append(_join(p[a, :ja + 2], p[b, jb + 2:], n))  # waypoint ja+1 of a, then b after jb+1
            break
        if len(out) >= count:
            break
    if not out:
        return np.zeros((0, n, dof), dtype=paths.dtype)
    return np.stack(out).astype(paths.dtype)


def _join(head: np.ndarray, tail: np.ndarray, n: int) -> np.ndarray:
    """The polyline head ++ tail (each piece keeping its waypoint spacing in time) resampled at n
    uniform times."""
    pts = np.concatenate([head, tail])
    step = 1.0 / (n - 1)
    times = np.arange(len(pts)) * step  # the junction segment takes one step like every other
    s = np.linspace(0.0, times[-1], n)
    return np.stack([np.interp(s, times, pts[:, d]) for d in range(pts.shape[1])], axis=-1)
