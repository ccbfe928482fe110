"""The batched torch checker and the independent python-fcl checker give the same flags.

Both read sphere centres from the robot's FK; the collision geometry is computed independently (torch
SDF in float32 with a tabulated accelerator vs FCL in float64). Exact agreement is required on
configurations outside a 1e-5 band around every decision boundary (obstacle, workspace,
self-collision), where float32 round-off can legitimately flip a verdict; the band holds well under 1%
of the samples, and the near-surface samples lie 1e-3..2e-2 away from it.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import torch

from fsdbench.errors import UserError
from fsdbench.geometry.fcl_checker import FCLChecker
from fsdbench.geometry.primitives import signed_distance
from fsdbench.geometry.robots import Panda
from fsdbench.geometry.validity import ValidityChecker
from fsdbench.registry import get_env

ENVS = ["simple2d", "dense2d", "spheres3d", "warehouse"]
SETTINGS = ["train", "extra"]
N = 10_000
BAND = 1e-5  # half-width of the excluded band around each decision boundary
F64 = torch.float64


@cache
def _panda64():
    return Panda(dtype=F64)


def _clearances(env, setting, q: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Float64 signed clearance to every decision boundary, [M, K] (sign irrelevant here)."""
    robot = env.robot
    qt = torch.as_tensor(q, dtype=F64)
    with torch.no_grad():
        c = qt[:, None, :] if robot.dof == 2 else _panda64().spheres(qt)
        r = torch.as_tensor(robot.sphere_radii, dtype=F64) + margin
        obst = env.obstacles(setting)
        terms = []
        if len(obst):
            terms.append(signed_distance(c, obst.tensors(F64)) - r)
        lo, hi = (torch.as_tensor(a, dtype=F64) for a in env.workspace_arrays())
        terms += [(c - r[:, None] - lo).flatten(1), (hi - c - r[:, None]).flatten(1)]
        if robot.dof > 3:
            terms.append(_panda64().self_collision_distance(qt, centers=c))
    return torch.cat(terms, dim=-1).numpy()


def _off_band(env, setting, q, margin=0.0):
    keep = np.abs(_clearances(env, setting, q, margin)).min(axis=-1) > BAND
    assert keep.mean() > 0.99, f"{(~keep).sum()} of {len(q)} samples in the boundary band"
    return q[keep]


def _pointmass_samples(env, setting, rng, margin=0.0) -> np.ndarray:
    """Half uniform, half within 1e-3..2e-2 of a collision boundary (obstacle inflated by the radius,
    on either side; a few near the workspace border)."""
    robot = env.robot
    uniform = robot.sample_uniform(N // 2 + N // 50, rng)
    cand = robot.sample_uniform(5 * N, rng)  # >= 5.5% of these lie in each band
    d = _clearances(env, setting, cand, margin)
    n_obst = d.shape[1] - 4
    obst = d[:, :n_obst].min(axis=1)
    inside, outside = cand[(obst > -2e-2) & (obst < -1e-3)], cand[(obst > 1e-3) & (obst < 2e-2)]
    k = N // 5
    assert len(inside) >= k and len(outside) >= k
    border = np.clip(robot.sample_uniform(N // 10, rng), -1, 1)
    ax = rng.integers(2, size=len(border))
    delta = rng.choice([-1, 1], len(border)) * rng.uniform(1e-3, 2e-2, len(border))
    border[np.arange(len(border)), ax] = rng.choice([-1, 1], len(border)) * (1 - 0.01 - margin + delta)
    return np.concatenate([uniform, inside[:k], outside[:k], border])


def _samples(env, setting, rng, margin=0.0):
    if env.robot.dof == 2:
        q = _pointmass_samples(env, setting, rng, margin)
    else:
        q = env.robot.sample_uniform(N + N // 50, rng)
    return _off_band(env, setting, q, margin)


def _compare(env, setting, q, margin=0.0):
    torch_flags = [f.numpy() for f in ValidityChecker(env, setting, margin=margin).config_flags(torch.tensor(q))]
    fcl_flags = FCLChecker(env, setting, margin=margin).config_flags(q)
    for name, a, b in zip(("obstacle", "self", "workspace"), torch_flags, fcl_flags, strict=True):
        assert a.dtype == b.dtype == np.bool_ and a.shape == b.shape == (len(q),)
        bad = np.flatnonzero(a != b)
        assert len(bad) == 0, f"{env.name}/{setting} {name}: {len(bad)} disagreements, e.g. q={q[bad[0]].tolist()}"
    return fcl_flags


@pytest.mark.parametrize("setting", SETTINGS)
@pytest.mark.parametrize("name", ENVS)
def test_flags_agree(name, setting):
    env = get_env(name)
    rng = np.random.default_rng([ENVS.index(name), SETTINGS.index(setting)])
    q = _samples(env, setting, rng)
    assert len(q) >= N
    obstacle, selfc, workspace = _compare(env, setting, q)
    # both classes occur
    assert 0 < obstacle.sum() < len(q)
    if env.robot.dof > 3:
        assert 0 < selfc.sum() < len(q)
    else:
        assert not selfc.any()
    if name != "warehouse":  # random Panda arms never leave the large warehouse workspace
        assert 0 < workspace.sum() < len(q)


@pytest.mark.parametrize("name", ["dense2d", "spheres3d", "warehouse"])
def test_flags_agree_with_margin(name):
    env = get_env(name)
    margin = 0.05
    rng = np.random.default_rng(7)
    q = _samples(env, "extra", rng, margin)[:3000]
    obstacle, _, _ = _compare(env, "extra", q, margin)
    # the margin makes more configurations collide
    plain = FCLChecker(env, "extra").config_flags(q)[0]
    assert obstacle.sum() > plain.sum() and not (plain & ~obstacle).any()


@pytest.mark.parametrize("name", ENVS)
def test_is_valid_matches_configs_valid(name):
    env = get_env(name)
    robot = env.robot
    rng = np.random.default_rng(3)
    n = 3000 if robot.dof == 2 else 300
    span = robot.q_upper - robot.q_lower
    q = rng.uniform(robot.q_lower - 0.05 * span, robot.q_upper + 0.05 * span, size=(n, robot.dof))
    q[:10] = np.clip(q[:10], robot.q_lower, robot.q_upper)  # exactly on the limits counts as inside
    q = _off_band(env, "extra", q)
    fc = FCLChecker(env, "extra")
    got = np.array([fc.is_valid(x) for x in q])
    want = ValidityChecker(env, "extra").configs_valid(q)
    np.testing.assert_array_equal(got, want)
    assert got.any() and (~got).any()
    assert fc.is_valid(list(q[0])) == got[0]  # a list is accepted too


def test_joint_limit_tolerance():
    env = get_env("spheres3d")
    fc, vc = FCLChecker(env), ValidityChecker(env)
    robot = env.robot
    q = np.array([0.0, 0.3, 0.0, -1.5, 0.0, 1.8, 0.0])
    assert fc.is_valid(q)
    n_inside_valid = 0
    for j in range(robot.dof):
        for bound, sign in ((robot.q_lower[j], -1), (robot.q_upper[j], 1)):
            qq = q.copy()
            qq[j] = bound + sign * 0.5e-6  # within the 1e-6 tolerance: the limits pass, collisions decide
            inside = fc.is_valid(qq)
            assert inside == bool(vc.configs_valid(qq[None])[0])
            n_inside_valid += inside
            qq[j] = bound + sign * 2e-6
            assert not fc.is_valid(qq)
            assert not vc.configs_valid(qq[None])[0]
    assert n_inside_valid > 0


def test_bad_input_raises():
    for name, dof in (("simple2d", 2), ("warehouse", 7)):
        fc = FCLChecker(get_env(name))
        with pytest.raises(UserError):
            fc.is_valid(np.zeros(dof + 1))
        with pytest.raises(UserError):
            fc.is_valid(np.full(dof, np.nan))
        with pytest.raises(UserError):
            fc.config_flags(np.zeros((3, dof + 1)))
        with pytest.raises(UserError):
            fc.config_flags(np.array([[np.inf] * dof]))
    with pytest.raises(UserError):
        FCLChecker(get_env("simple2d"), setting="bogus")


@pytest.mark.parametrize("margin", [0.0, 0.03])
def test_self_collision_pairs_on_synthetic_centres(margin):
    """Random sphere clouds exercise every self-collision group, including link4 vs the base column,
    which random arm configurations never reach. FCL's self flag must equal Panda.self_collision."""
    env = get_env("spheres3d")
    robot = env.robot
    fc = FCLChecker(env, margin=margin)
    rng = np.random.default_rng(11)
    c = rng.uniform([-0.4, -0.4, -0.1], [0.4, 0.4, 0.6], size=(3000, len(robot.sphere_radii), 3))
    ct = torch.tensor(c)
    d = _panda64().self_collision_distance(None, centers=ct).numpy()
    keep = np.abs(d).min(axis=1) > BAND
    c, ct, d = c[keep], ct[keep], d[keep]
    want = robot.self_collision(None, centers=ct).numpy()
    got = np.array([fc._collisions(ci)[1] for ci in c])
    np.testing.assert_array_equal(got, want)
    # every group of pairs decides some samples on its own
    upper, link2, link4, base_c, _, _ = _panda64()._self_groups
    n1, n2 = len(upper) * len(link2), len(upper) * len(base_c)
    groups = [(d[:, :n1] < 0).any(1), (d[:, n1:n1 + n2] < 0).any(1), (d[:, n1 + n2:] < 0).any(1)]
    for i, g in enumerate(groups):
        alone = g & ~np.any([h for j, h in enumerate(groups) if j != i], axis=0)
        assert alone.sum() > 0, f"group {i} never decides alone"
    assert (~want).sum() > 0
