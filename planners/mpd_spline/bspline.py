"""Clamped B-splines for MPD-Spline: knots, vectorised basis matrices, derivatives, least-squares fit.

Conventions (mpd-splines-reference §2.1): degree d, n control points, clamped knot vector
`linspace(0, 1, n + 1 - d)` padded with d repeated end values on each side (n + d + 1 knots).

The basis is computed by the Cox–de Boor recursion vectorised over *all* phase values and *all*
basis functions at once (one numpy pass per degree, d + 1 passes in total): no per-point or
per-function Python recursion, so a basis at any resolution N costs O(N·n·d) array work.
Derivatives use the exact derivative spline: the derivative of Σ c_i B_{i,d} is a degree d−1 spline on
the knots t[1:-1] with control points d·(c_{i+1} − c_i)/(t_{i+d+1} − t_{i+1}), i.e. a fixed
difference matrix applied to the control points.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


def clamped_knots(n_control: int, degree: int) -> np.ndarray:
    if n_control <= degree:
        raise ValueError(f"a degree-{degree} B-spline needs more than {degree} control points, got {n_control}")
    inner = np.linspace(0.0, 1.0, n_control + 1 - degree)
    return np.concatenate([np.zeros(degree), inner, np.ones(degree)])


def basis_matrix(tau, knots: np.ndarray, degree: int) -> np.ndarray:
    """B_{i,degree}(tau_j) as an array [len(tau), len(knots) - degree - 1] (float64).

    The right end of the domain belongs to the last non-empty knot span, so the basis is a partition
    of unity on the closed interval [t_degree, t_{-degree-1}] (clamped: [0, 1])."""
    tau = np.atleast_1d(np.asarray(tau, dtype=np.float64))
    t = np.asarray(knots, dtype=np.float64)
    n_spans = len(t) - 1
    lo, hi = t[degree], t[-degree - 1]
    x = np.clip(tau, lo, hi)[:, None]  # [M, 1]
    # degree 0: indicator of the half-open span [t_i, t_{i+1}); the closed right end goes to the last
    # non-empty span
    B = ((t[None, :-1] <= x) & (x < t[None, 1:])).astype(np.float64)  # [M, n_spans]
    last = np.max(np.nonzero(t[:-1] < t[1:])[0])
    B[x[:, 0] >= hi, :] = 0.0
    B[x[:, 0] >= hi, last] = 1.0
    for p in range(1, degree + 1):
        m = n_spans - p  # number of degree-p functions
        left_den = t[p:p + m] - t[:m]  # t_{i+p} - t_i
        right_den = t[p + 1:p + 1 + m] - t[1:1 + m]  # t_{i+p+1} - t_{i+1}
        with np.errstate(divide="ignore", invalid="ignore"):
            wl = np.where(left_den > 0, (x - t[None, :m]) / np.where(left_den > 0, left_den, 1.0), 0.0)
            wr = np.where(right_den > 0, (t[None, p + 1:p + 1 + m] - x) / np.where(right_den > 0, right_den, 1.0),
                          0.0)
        B = wl * B[:, :m] + wr * B[:, 1:m + 1]
    return B


def derivative_matrix(knots: np.ndarray, degree: int) -> np.ndarray:
    """D [n−1, n] with (derivative-spline control points) = D @ (control points)."""
    t = np.asarray(knots, dtype=np.float64)
    n = len(t) - degree - 1
    den = t[degree + 1:degree + n] - t[1:n]  # t_{i+d+1} - t_{i+1}, i = 0..n-2
    coef = np.where(den > 0, degree / np.where(den > 0, den, 1.0), 0.0)
    D = np.zeros((n - 1, n))
    idx = np.arange(n - 1)
    D[idx, idx] = -coef
    D[idx, idx + 1] = coef
    return D


def basis_with_derivatives(tau, knots: np.ndarray, degree: int, order: int = 2) -> list[np.ndarray]:
    """[B, B', B'', ...] up to `order`, each [len(tau), n]: the k-th derivative of the spline with
    control points C is (basis list)[k] @ C."""
    out = [basis_matrix(tau, knots, degree)]
    chain = np.eye(len(knots) - degree - 1)
    t, d = np.asarray(knots, dtype=np.float64), degree
    for _ in range(order):
        if d == 0:
            out.append(np.zeros_like(out[0]))
            continue
        chain = derivative_matrix(t, d) @ chain
        t, d = t[1:-1], d - 1
        out.append(basis_matrix(tau, t, d) @ chain)
    return out


class BSpline:
    """A clamped B-spline family with `n_control` control points of degree `degree` on τ ∈ [0, 1]."""

    def __init__(self, n_control: int, degree: int = 5):
        self.n_control, self.degree = int(n_control), int(degree)
        self.knots = clamped_knots(self.n_control, self.degree)

    def basis(self, tau) -> np.ndarray:
        return basis_matrix(tau, self.knots, self.degree)

    def basis_derivatives(self, tau, order: int = 2) -> list[np.ndarray]:
        return basis_with_derivatives(tau, self.knots, self.degree, order)

    def grid_basis(self, N: int) -> np.ndarray:
        """Basis at N uniform phase values (cached)."""
        return _grid_basis(self.n_control, self.degree, int(N))

    def grid_basis_derivatives(self, N: int, order: int = 2) -> tuple[np.ndarray, ...]:
        return _grid_basis_derivs(self.n_control, self.degree, int(N), int(order))


@lru_cache(maxsize=64)
def _grid_basis(n: int, d: int, N: int) -> np.ndarray:
    B = basis_matrix(np.linspace(0.0, 1.0, N), clamped_knots(n, d), d)
    B.setflags(write=False)
    return B


@lru_cache(maxsize=16)
def _grid_basis_derivs(n: int, d: int, N: int, order: int) -> tuple[np.ndarray, ...]:
    out = tuple(basis_with_derivatives(np.linspace(0.0, 1.0, N), clamped_knots(n, d), d, order))
    for a in out:
        a.setflags(write=False)
    return out


# ---- fixed end control points and least-squares fit ------------------------------------------------
N_FIXED_EACH_END = 3  # q, zero velocity, zero acceleration (cp[0]=cp[1]=cp[2]=q_s; same at the goal)


def learnable_count(desired_control_points: int, multiple: int = 8) -> int:
    """Learnable control points: desired − 6 fixed, rounded *up* to a multiple of `multiple` (the
    U-Net needs a length divisible by 2^(levels−1)); the spline then has learnable + 6 points."""
    free = max(1, int(desired_control_points) - 2 * N_FIXED_EACH_END)
    return int(-(-free // multiple) * multiple)


def full_control_points(learn, q_s, q_g):
    """[..., n_learn + 6, dof] from learnable points [..., n_learn, dof] and endpoints [..., dof]
    (works for numpy arrays and torch tensors)."""
    k = N_FIXED_EACH_END
    if isinstance(learn, np.ndarray):
        s = np.repeat(np.asarray(q_s)[..., None, :], k, axis=-2)
        g = np.repeat(np.asarray(q_g)[..., None, :], k, axis=-2)
        return np.concatenate([s, learn, g], axis=-2)
    import torch

    s = q_s[..., None, :].expand(*q_s.shape[:-1], k, q_s.shape[-1])
    g = q_g[..., None, :].expand(*q_g.shape[:-1], k, q_g.shape[-1])
    return torch.cat([s.to(learn.dtype), learn, g.to(learn.dtype)], dim=-2)


def fit_learnable(spline: BSpline, trajs: np.ndarray, q_s: np.ndarray, q_g: np.ndarray,
                  tau: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares learnable control points for trajectories [B, M, dof] sampled at phase `tau`
    (default uniform on [0, 1]), with the 3 + 3 end control points fixed to q_s / q_g [B, dof].

    Minimises Σ_j ‖q(τ_j) − x_j‖² over the learnable points (one pseudo-inverse, all trajectories
    and dofs at once). Returns (learnable [B, n_learn, dof], fitted trajectories [B, M, dof])."""
    trajs = np.asarray(trajs, dtype=np.float64)
    B_, M, dof = trajs.shape
    tau = np.linspace(0.0, 1.0, M) if tau is None else np.asarray(tau, dtype=np.float64)
    A = spline.basis(tau)  # [M, n]
    k = N_FIXED_EACH_END
    a_s, a_g, A_l = A[:, :k].sum(1), A[:, -k:].sum(1), A[:, k:-k]
    target = trajs - a_s[None, :, None] * q_s[:, None, :] - a_g[None, :, None] * q_g[:, None, :]
    P = np.linalg.pinv(A_l)  # [n_learn, M]
    learn = np.einsum("lm,bmd->bld", P, target)
    fitted = np.einsum("mn,bnd->bmd", A, full_control_points(learn, q_s, q_g))
    return learn, fitted
