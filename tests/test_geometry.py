"""Signed distances of the obstacle primitives and the exactness of the tabulated-SDF accelerator."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fsdbench.geometry.primitives import Box, DistanceGrid, ObstacleSet, Sphere, box_sdf, signed_distance
from fsdbench.registry import get_env

F64 = torch.float64


def _ref_box_sdf(p: np.ndarray, c: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Reference box distance (numpy): outside = distance to the clamped point, inside = -distance
    to the nearest face."""
    lo, hi = c - h, c + h
    closest = np.clip(p, lo, hi)
    outside = np.linalg.norm(p - closest, axis=-1)
    depth = np.minimum(p - lo, hi - p).min(axis=-1)
    inside = np.all((p > lo) & (p < hi), axis=-1)
    return np.where(inside, -depth, outside)


# ---- spheres ---------------------------------------------------------------------------------------
def test_sphere_sdf():
    obs = ObstacleSet(3, spheres=(Sphere((0.1, -0.2, 0.3), 0.25),))
    c = torch.tensor([0.1, -0.2, 0.3], dtype=F64)
    assert obs.sdf(c).item() == pytest.approx(-0.25, abs=1e-15)
    u = torch.tensor([2.0, -1.0, 2.0], dtype=F64) / 3.0  # unit vector
    for t in (0.0, 0.1, 0.25, 0.4, 3.0):
        assert obs.sdf(c + t * u).item() == pytest.approx(t - 0.25, abs=1e-12)
    disc = ObstacleSet(2, spheres=(Sphere((0.5, 0.5), 0.1),))
    assert disc.sdf(torch.tensor([[0.5, 0.5], [0.5, 0.7]], dtype=F64)).tolist() == pytest.approx([-0.1, 0.1])


def test_union_is_minimum_and_empty_set_is_inf():
    a = ObstacleSet(2, spheres=(Sphere((0.0, 0.0), 0.1),))
    b = ObstacleSet(2, boxes=(Box((1.0, 0.0), (0.2, 0.2)),))
    p = torch.tensor([[0.3, 0.0], [0.7, 0.0], [0.5, 0.0]], dtype=F64)
    np.testing.assert_allclose(a.union(b).sdf(p).numpy(), torch.minimum(a.sdf(p), b.sdf(p)).numpy())
    np.testing.assert_allclose(a.union(b).sdf(p).numpy(), [0.2, 0.2, 0.4], atol=1e-12)
    assert torch.isinf(ObstacleSet(2).sdf(p)).all()
    with pytest.raises(ValueError):
        a.union(ObstacleSet(3))
    with pytest.raises(ValueError):
        ObstacleSet(3, spheres=(Sphere((0.0, 0.0), 0.1),))


# ---- boxes -----------------------------------------------------------------------------------------
BOX_C = np.array([0.2, -0.1, 0.4])
BOX_SIZE = np.array([0.6, 0.4, 0.2])  # full sizes -> half sizes (0.3, 0.2, 0.1)
BOX_H = BOX_SIZE / 2


@pytest.mark.parametrize("offset, expected", [
    ((0.0, 0.0, 0.0), -0.1),  # centre: depth to the nearest (z) face
    ((0.25, 0.0, 0.0), -0.05),  # inside, nearest face is +x
    ((0.0, -0.19, 0.05), -0.01),  # inside, nearest face is -y
    ((0.3, 0.0, 0.0), 0.0),  # on a face
    ((0.3, 0.2, 0.1), 0.0),  # on a corner
    ((0.5, 0.0, 0.0), 0.2),  # face region
    ((0.0, 0.0, -0.35), 0.25),  # face region (-z)
    ((0.6, 0.6, 0.0), 0.5),  # edge region: hypot(0.3, 0.4)
    ((-0.3 - 0.1, 0.2 + 0.2, 0.1 + 0.2), 0.3),  # corner region: |(0.1, 0.2, 0.2)| = 0.3
    ((0.3 + 1.0, -0.2 - 2.0, -0.1 - 2.0), 3.0),  # corner region: |(1, 2, 2)| = 3
])
def test_box_sdf_cases(offset, expected):
    p = torch.tensor(BOX_C + np.array(offset), dtype=F64)
    d = box_sdf(p, torch.tensor(BOX_C), torch.tensor(BOX_H)).item()
    assert d == pytest.approx(expected, abs=1e-12)
    obs = ObstacleSet(3, boxes=(Box(tuple(BOX_C), tuple(BOX_SIZE)),))
    assert obs.sdf(p).item() == pytest.approx(expected, abs=1e-12)


def test_box_sdf_matches_reference_on_random_points():
    rng = np.random.default_rng(0)
    p = BOX_C + rng.uniform(-1.0, 1.0, size=(20000, 3)) * (BOX_H + 0.3)
    d = box_sdf(torch.tensor(p), torch.tensor(BOX_C), torch.tensor(BOX_H)).numpy()
    np.testing.assert_allclose(d, _ref_box_sdf(p, BOX_C, BOX_H), atol=1e-12)
    # every region occurs: inside, face, edge and corner regions (count of axes outside the slab)
    n_out = (np.abs(p - BOX_C) > BOX_H).sum(axis=-1)
    assert set(np.unique(n_out)) == {0, 1, 2, 3}
    # exact Euclidean distance in the corner regions (not a rounded or L-inf approximation)
    corner = n_out == 3
    expected = np.linalg.norm(np.abs(p[corner] - BOX_C) - BOX_H, axis=-1)
    np.testing.assert_allclose(d[corner], expected, atol=1e-12)


def test_box_sdf_2d_and_uses_full_sizes():
    b = Box((0.5, 0.5), (0.2, 0.4))
    assert b.half == (0.1, 0.2)
    obs = ObstacleSet(2, boxes=(b,))
    p = torch.tensor([[0.5, 0.5], [0.65, 0.5], [0.5, 0.75], [0.65, 0.75], [0.5, 0.6]], dtype=F64)
    np.testing.assert_allclose(obs.sdf(p).numpy(), [-0.1, 0.05, 0.05, math.hypot(0.05, 0.05), -0.1],
                               atol=1e-12)


def test_sdf_gradient_is_unit_outside():
    obs = ObstacleSet(3, spheres=(Sphere((0.0, 0.0, 0.0), 0.2),), boxes=(Box((1.0, 0.0, 0.0), (0.2, 0.2, 0.2)),))
    p = torch.tensor([[0.0, 0.5, 0.0], [1.3, 0.3, 0.2], [0.5, -0.5, 0.5]], dtype=F64, requires_grad=True)
    obs.sdf(p).sum().backward()
    np.testing.assert_allclose(p.grad.norm(dim=-1).numpy(), 1.0, atol=1e-12)


@pytest.mark.parametrize("name", ["warehouse", "spheres3d", "dense2d"])
def test_differentiable_sdf_equals_the_all_obstacles_sdf(name):
    """Under autograd, signed_distance differentiates only each point's nearest sphere and box; its
    values and gradients equal those of the minimum over every obstacle."""
    from fsdbench.geometry.primitives import _all_obstacles_distance

    env = get_env(name)
    obst = env.obstacles("extra").tensors(F64)
    lo, hi = (torch.as_tensor(a) for a in env.workspace_arrays())
    pts = lo + (hi - lo) * torch.rand(2000, len(lo), generator=torch.Generator().manual_seed(0), dtype=F64)
    grads = []
    for fn in (signed_distance, _all_obstacles_distance):
        p = pts.clone().requires_grad_(True)
        d = fn(p, obst)
        (g,) = torch.autograd.grad((d * torch.linspace(0.5, 1.5, len(d), dtype=F64)).sum(), p)
        grads.append((d.detach(), g))
    torch.testing.assert_close(grads[0][0], grads[1][0], rtol=0, atol=0)
    torch.testing.assert_close(grads[0][1], grads[1][1], rtol=0, atol=1e-12)


# ---- DistanceGrid ----------------------------------------------------------------------------------
def _near_surface_points(obstacles: ObstacleSet, radii: np.ndarray, n: int, rng) -> np.ndarray:
    """Points whose sphere (one of `radii`) is within ~1e-7..1e-2 of touching an obstacle: sample on
    the inflated surfaces of random obstacles, then step along the outward direction."""
    arr = obstacles.arrays()
    dim = obstacles.dim
    out = []
    for _ in range(n):
        r = rng.choice(radii)
        delta = rng.choice([-1, 1]) * 10 ** rng.uniform(-7, -2)
        if len(arr["sphere_r"]) and (not len(arr["box_h"]) or rng.random() < 0.5):
            i = rng.integers(len(arr["sphere_r"]))
            u = rng.normal(size=dim)
            u /= np.linalg.norm(u)
            out.append(arr["sphere_c"][i] + u * (arr["sphere_r"][i] + r + delta))
        else:
            i = rng.integers(len(arr["box_h"]))
            c, h = arr["box_c"][i], arr["box_h"][i]
            # a random point on the box surface, pushed out along the face normal
            p = c + rng.uniform(-1, 1, dim) * h
            ax = rng.integers(dim)
            sign = rng.choice([-1, 1])
            p[ax] = c[ax] + sign * (h[ax] + r + delta)
            out.append(p)
    return np.array(out)


def _grid_cases():
    return [("simple2d", "extra", 0.005), ("dense2d", "extra", 0.005), ("dense2d", "train", 0.013),
            ("spheres3d", "extra", 0.04), ("warehouse", "extra", 0.05)]


@pytest.mark.parametrize("name, setting, cell", _grid_cases())
def test_distance_grid_equals_analytic_test(name, setting, cell):
    env = get_env(name)
    obstacles = env.obstacles(setting)
    lo, hi = env.workspace_arrays()
    grid = DistanceGrid(obstacles, lo - 0.1, hi + 0.1, cell)
    dim = obstacles.dim
    radii = np.array([0.01, 0.04, 0.085]) if dim == 3 else np.array([0.01, 0.03, 0.06])
    rng = np.random.default_rng(1)
    S = len(radii)
    uniform = rng.uniform(lo - 0.3, hi + 0.3, size=(6000, S, dim))  # includes points outside the grid
    near = _near_surface_points(obstacles, radii, 6000, rng)
    pts = np.concatenate([uniform.reshape(-1, dim), near]).astype(np.float32)
    pts = torch.tensor(pts[: len(pts) // S * S].reshape(-1, S, dim))
    r = torch.tensor(radii, dtype=torch.float32)
    hit = grid.collides(pts, r)
    analytic = signed_distance(pts, obstacles.tensors(torch.float32)) < r
    assert hit.shape == analytic.shape == pts.shape[:2]
    assert torch.equal(hit, analytic)
    # the sample covers both verdicts, points outside the grid, and the tabulated (certain) path
    outside = ((pts < torch.tensor(lo - 0.1)) | (pts > torch.tensor(hi + 0.1))).any(-1)
    assert hit.any() and (~hit).any() and outside.any()
    g = grid.values[(torch.floor((pts - grid.lo) / grid.cell).long().clamp(min=0) * grid.strides)
                    .sum(-1).clamp(max=len(grid.values) - 1)]
    certain = ((g - grid.half_diag >= r) | (g + grid.half_diag < r)) & ~outside
    assert certain.float().mean() > 0.5


def test_distance_grid_float64_points_match_float64_sdf():
    obstacles = get_env("dense2d").obstacles("extra")
    grid = DistanceGrid(obstacles, (-1.1, -1.1), (1.1, 1.1), 0.01, dtype=F64)
    rng = np.random.default_rng(2)
    pts = np.concatenate([rng.uniform(-1.3, 1.3, (5000, 2)),
                          _near_surface_points(obstacles, np.array([0.01]), 5000, rng)])
    pts = torch.tensor(pts)[:, None, :]
    r = torch.tensor([0.01], dtype=F64)
    assert torch.equal(grid.collides(pts, r), signed_distance(pts, obstacles.tensors(F64)) < r)


@pytest.mark.parametrize("name", ["dense2d", "warehouse"])
def test_distance_grid_bounds_hold_the_distance(name):
    """`bounds` (the checker's path): lower ≤ sdf ≤ upper wherever the grid covers the points, and
    uncovered sets get (−inf, +inf)."""
    env = get_env(name)
    obstacles = env.obstacles("extra")
    lo, hi = env.workspace_arrays()
    grid = DistanceGrid(obstacles, lo - 0.1, hi + 0.1, 0.005 if obstacles.dim == 2 else 0.03)
    rng = np.random.default_rng(4)
    pts = torch.tensor(rng.uniform(lo - 0.2, hi + 0.2, size=(3000, 5, obstacles.dim)), dtype=torch.float32)
    covered = grid.covers(pts.amin(dim=1), pts.amax(dim=1))
    assert covered.any() and (~covered).any()
    upper, lower = grid.bounds(pts.transpose(1, 2), covered)
    sdf = signed_distance(pts.double(), obstacles.tensors(F64))
    assert ((lower.double() <= sdf) & (sdf <= upper.double()))[covered].all()
    assert torch.isinf(upper[~covered]).all() and torch.isinf(lower[~covered]).all()


def test_distance_grid_cache_reproduces_the_tabulation_and_a_corrupt_file_is_rebuilt(tmp_path):
    """A grid read back from its cache file equals a fresh tabulation; another obstacle set or dtype
    gets its own file; a truncated file is detected and tabulated again, not used."""
    env = get_env("warehouse")
    lo, hi = env.workspace_arrays()
    fresh = DistanceGrid(env.obstacles("extra"), lo, hi, 0.05)
    first = DistanceGrid(env.obstacles("extra"), lo, hi, 0.05, cache_dir=tmp_path)
    files = list(tmp_path.glob("sdf-grid-*.npz"))
    assert len(files) == 1
    cached = DistanceGrid(env.obstacles("extra"), lo, hi, 0.05, cache_dir=tmp_path)
    assert torch.equal(cached.values, fresh.values) and torch.equal(first.values, fresh.values)
    DistanceGrid(env.obstacles("train"), lo, hi, 0.05, cache_dir=tmp_path)
    DistanceGrid(env.obstacles("extra"), lo, hi, 0.05, dtype=F64, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("sdf-grid-*.npz"))) == 3
    files[0].write_bytes(files[0].read_bytes()[:1000])
    rebuilt = DistanceGrid(env.obstacles("extra"), lo, hi, 0.05, cache_dir=tmp_path)
    assert torch.equal(rebuilt.values, fresh.values)
    again = DistanceGrid(env.obstacles("extra"), lo, hi, 0.05, cache_dir=tmp_path)  # the rewritten file
    assert torch.equal(again.values, fresh.values)
