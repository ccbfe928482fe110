"""Smooth resampling of paths and trajectories (cubic splines, vectorised over batch and dof)."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline


def path_to_trajectory(points: np.ndarray, n: int) -> np.ndarray:
    """A planner path (waypoints [m, dof], m >= 2) resampled to n waypoints, tau uniform on [0, 1].

    The interpolant is a cubic spline through the waypoints parameterised by normalised chord
    length (so the speed is roughly uniform); endpoints are kept exactly. Two-point paths are
    straight lines.
    """
    points = np.asarray(points, dtype=np.float64)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9])
    points = points[keep]
    tau = np.linspace(0.0, 1.0, n)
    if len(points) < 2:
        return np.repeat(points[:1], n, axis=0)
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    s = chord / chord[-1]
    if len(points) == 2:
        out = points[0] + tau[:, None] * (points[1] - points[0])
    else:
        out = CubicSpline(s, points, axis=0, bc_type="natural")(tau)
    out[0], out[-1] = points[0], points[-1]
    return out


def polyline_to_trajectory(points: np.ndarray, n: int) -> np.ndarray:
    """A piecewise-linear path (waypoints [m, dof]) as n waypoints on the same polyline: every vertex
    is kept when m ≤ n, and the other n − m points are spread over the segments by length, so the
    trajectory read piecewise-linearly is the path itself (a spline would cut or overshoot corners).
    With m > n, n points uniform in arc length."""
    points = np.asarray(points, dtype=np.float64)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-12])
    points = points[keep]
    if len(points) < 2:
        return np.repeat(points[:1], n, axis=0)
    lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
    chord = np.concatenate([[0.0], np.cumsum(lengths)])
    if len(points) > n:
        s = np.linspace(0.0, chord[-1], n)
        out = np.stack([np.interp(s, chord, points[:, d]) for d in range(points.shape[1])], axis=1)
    else:
        extra = n - len(points)  # interior points per segment, by largest remainder of its length share
        share = lengths / lengths.sum() * extra
        per = np.floor(share).astype(int)
        per[np.argsort(share - per)[::-1][:extra - per.sum()]] += 1
        parts = [points[i] + np.arange(per[i] + 1)[:, None] / (per[i] + 1) * (points[i + 1] - points[i])
                 for i in range(len(lengths))]
        out = np.concatenate([*parts, points[-1:]])
    out[0], out[-1] = points[0], points[-1]
    return out


def resample(trajs: np.ndarray, n: int, with_velocity: bool = False):
    """Trajectories [B, M, dof] on tau uniform in [0, 1] resampled to n waypoints.

    The same cubic interpolant (not-a-knot spline in tau) for every n; it passes through the stored
    waypoints, so values at shared tau agree and endpoints are exact. With `with_velocity`, also
    returns d/dtau of the interpolant.
    """
    trajs = np.asarray(trajs, dtype=np.float64)
    m = trajs.shape[1]
    if n == m and not with_velocity:
        return trajs.copy()
    tau_src = np.linspace(0.0, 1.0, m)
    tau = np.linspace(0.0, 1.0, n)
    spline = CubicSpline(tau_src, trajs, axis=1)
    out = spline(tau)
    out[:, 0], out[:, -1] = trajs[:, 0], trajs[:, -1]
    if with_velocity:
        return out, spline(tau, 1)
    return out
