"""Trajectory validity: verdicts, reasons, resolution independence, the mpd mode and bad input."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import torch

from fsdbench.errors import UserError
from fsdbench.geometry.fcl_checker import FCLChecker
from fsdbench.geometry.validity import FLOAT32_BAND, MPD_POINTS_PER_SEGMENT, ValidityChecker
from fsdbench.registry import get_env

RESOLUTIONS = (3, 64, 1024)

DISC0 = np.array([-0.433785, 0.333464])  # a Dense2D disc (radius 0.125)
PANDA_BASE = np.array([0.0, 0.3, 0.0, -1.5, 0.0, 1.8, 0.0])


def _with_q1(q1: float) -> np.ndarray:
    q = PANDA_BASE.copy()
    q[0] = q1
    return q


# (environment, setting, start, goal, expected reason): straight lines between valid endpoints.
LINES = {
    "pm_through_disc": ("dense2d", "train", DISC0 - [0.0, 0.2], DISC0 + [0.0, 0.2], "obstacle"),
    "pm_free": ("dense2d", "train", np.array([-0.95, -0.2]), np.array([-0.95, 0.2]), "valid"),
    "pm_free_diagonal": ("dense2d", "train", np.array([-0.1, 0.3]), np.array([0.25, 0.35]), "valid"),
    "panda_sweep_obstacle": ("spheres3d", "train", _with_q1(-2.0), _with_q1(-0.6), "obstacle"),
    "panda_free": ("spheres3d", "train", _with_q1(-0.3), _with_q1(0.3), "valid"),
}


@cache
def _checker(name, setting="train", checker="exact"):
    return ValidityChecker(get_env(name), setting, checker=checker)


@cache
def _fcl(name, setting="train"):
    return FCLChecker(get_env(name), setting)


def _line(a, b, n):
    return np.linspace(a, b, n)


@pytest.mark.parametrize("case", sorted(LINES))
def test_straight_line_verdict_at_every_resolution(case):
    name, setting, a, b, expected = LINES[case]
    fc = _fcl(name, setting)
    assert fc.is_valid(a) and fc.is_valid(b), "endpoints must be valid for the test to mean something"
    vc = _checker(name, setting)
    for n in RESOLUTIONS:
        res = vc.check(_line(a, b, n))
        assert res.reason == [expected], f"N={n}"
        assert res.valid.tolist() == [expected == "valid"]
        assert (res.n_colliding[0] > 0) == (expected != "valid")
        assert res.n_checked[0] >= n  # every waypoint is checked
    # batched: all resolutions resampled to one N in a single call, plus the reversed path
    trajs = np.stack([_line(a, b, 64), _line(b, a, 64)])
    assert vc.check(trajs).reason == [expected, expected]
    # the independent FCL checker on a dense sampling of the same segment agrees
    dense = _line(a, b, 501)
    assert all(fc.is_valid(q) for q in dense) == (expected == "valid")


def test_check_spacing_is_at_most_check_step():
    for name, a, b in (("dense2d", *LINES["pm_free"][2:4]), ("spheres3d", *LINES["panda_free"][2:4])):
        vc = _checker(name)
        robot = vc.robot
        pts, idx = vc.densify(torch.tensor(_line(a, b, 7))[None])
        steps = robot.step_distance(pts[1:] - pts[:-1])
        assert (steps <= robot.check_step + 1e-12).all()
        assert torch.equal(idx, torch.zeros(len(pts), dtype=idx.dtype))
        np.testing.assert_allclose(pts[0].numpy(), a)
        np.testing.assert_allclose(pts[-1].numpy(), b)
        # resolution-independent count: the number of checks only depends on the path length
        expected = int(np.ceil(robot.step_distance(torch.tensor(b - a)).item() / robot.check_step)) + 1
        assert int(vc.check(_line(a, b, 2)).n_checked[0]) == expected


def test_reasons_in_a_batch():
    vc = _checker("dense2d")
    free = _line(*LINES["pm_free"][2:4], 16)
    hit = _line(*LINES["pm_through_disc"][2:4], 16)
    out = free.copy()
    out[5] = [1.2, 0.0]
    res = vc.check(np.stack([free, hit, out]))
    assert res.reason == ["valid", "obstacle", "limits"]
    assert res.valid.tolist() == [True, False, False]
    assert res.valid_fraction == pytest.approx(1 / 3)
    assert res.to_json() == {"valid": [True, False, False], "reason": ["valid", "obstacle", "limits"]}


def test_limits_reason():
    # point mass: a waypoint outside [-1, 1]^2
    vc = _checker("simple2d")
    traj = np.array([[0.0, -0.95], [0.5, -0.95], [1.0 + 1e-3, -0.95]])
    assert vc.check(traj).reason == ["limits"]
    traj[-1, 0] = 1.0 + 0.5e-6  # within the round-off tolerance
    assert vc.check(traj).reason != ["limits"]
    # Panda: joint 4 above its upper limit -0.0698 at one waypoint
    vc = _checker("spheres3d")
    traj = _line(*LINES["panda_free"][2:4], 8)
    traj[3, 3] = 0.0
    assert vc.check(traj).reason == ["limits"]


def test_workspace_reason_panda():
    # almost upright arm (joint 4 just inside its limit): link 5-7 spheres rise above z = 1
    q = np.array([0.0, 0.0, 0.0, -0.1, 0.0, 1.57, 0.0])
    vc = _checker("spheres3d")
    assert vc.within_limits(torch.tensor(q)).item()
    ob, se, ws = (f.item() for f in vc.config_flags(torch.tensor(q[None])))
    assert (ob, se, ws) == (False, False, True)
    c = vc.robot.spheres(torch.tensor(q, dtype=torch.float32))
    assert (c[:, 2] + torch.as_tensor(vc.robot.sphere_radii, dtype=torch.float32)).max() > 1.0
    q2 = q.copy()
    q2[0] = 0.2
    assert vc.check(np.stack([q, q2])).reason == ["workspace"]
    assert not _fcl("spheres3d").is_valid(q)


def test_self_reason_panda():
    env = get_env("warehouse")
    q = env.robot.sample_uniform(1000, np.random.default_rng(0))
    ob, se, ws = _fcl("warehouse").config_flags(q)
    pick = np.flatnonzero(se & ~ob & ~ws)
    assert len(pick)
    qs = q[pick[0]]
    assert _checker("warehouse").check(np.stack([qs, qs])).reason == ["self"]


@pytest.mark.parametrize("case", ["pm_through_disc", "pm_free", "panda_free"])
def test_mpd_checker_counts_five_points_per_segment(case):
    name, setting, a, b, _ = LINES[case]
    vc = _checker(name, setting, "mpd")
    for n in RESOLUTIONS:
        res = vc.check(_line(a, b, n))
        assert res.n_checked.tolist() == [MPD_POINTS_PER_SEGMENT * (n - 1)]
        assert res.reason[0] in ("valid", "obstacle", "self", "workspace")
    res = vc.check(np.stack([_line(a, b, 64)] * 3))
    assert res.n_checked.tolist() == [5 * 63] * 3
    # the mpd mode treats the point mass as a point with a 0.01 margin: same verdict here
    if name == "dense2d":
        assert res.reason == [LINES[case][4]] * 3


def test_mpd_checker_skips_waypoints():
    # The only configuration in collision is the middle waypoint (0.13 from the disc centre, inside
    # radius 0.125 + 0.01); the 5 interpolated points of each segment stay >= 0.163 away. The
    # 5-point rule never checks waypoints, so it misses the collision; the exact checker does not.
    up = np.array([0.0, 1.0])
    traj = np.array([DISC0 + 0.33 * up, DISC0 + 0.13 * up, DISC0 + 0.33 * up])
    assert _checker("dense2d", "train", "mpd").check(traj).reason == ["valid"]
    exact = _checker("dense2d").check(traj, exhaustive=True)
    assert exact.reason == ["obstacle"]
    assert 2 * 40 + 1 <= exact.n_checked[0] <= 2 * 41 + 1  # 0.2 / 0.005 steps per segment, up to round-off


def test_bad_input_raises():
    vc = _checker("simple2d")
    with pytest.raises(UserError):
        vc.check(np.zeros((5, 3)))  # wrong dof
    with pytest.raises(UserError):
        vc.check(np.zeros((2, 5, 7)))
    with pytest.raises(UserError):
        vc.check(np.array([[0.0, 0.0], [np.nan, 0.1]]))
    with pytest.raises(UserError):
        vc.check(np.array([[0.0, 0.0], [np.inf, 0.1]]))
    with pytest.raises(UserError):
        vc.check(np.zeros((1, 2)))  # a single waypoint is not a path
    with pytest.raises(UserError):
        vc.check(np.zeros(2))
    with pytest.raises(UserError):
        _checker("spheres3d").check(np.zeros((4, 2)))
    with pytest.raises(UserError):
        ValidityChecker(get_env("simple2d"), checker="bogus")
    with pytest.raises(UserError):
        ValidityChecker(get_env("simple2d"), setting="bogus")
    with pytest.raises(UserError):
        get_env("simple2d").robot.validate_q(np.array([0.0, np.nan]))
    with pytest.raises(UserError):
        get_env("simple2d").robot.validate_q(np.zeros(3))


@pytest.mark.parametrize("env_name,setting,margin", [("dense2d", "train", 0.02), ("simple2d", "extra", 0.0),
                                                     ("spheres3d", "train", 0.05)])
def test_segment_valid_agrees_with_check(env_name, setting, margin):
    """The per-edge path OMPL calls gives `check`'s verdict on the 2-waypoint path (both outcomes
    well represented: short and long edges, some leaving the joint box)."""
    env = get_env(env_name)
    chk = ValidityChecker(env, setting, margin=margin)
    rng = np.random.default_rng(3)
    n = 1500 if env.dof == 2 else 60
    a = env.robot.sample_uniform(n, rng)
    step = rng.normal(size=a.shape) * rng.choice([0.02, 0.2, 1.0], size=(n, 1))
    b = a + step
    fast = np.array([chk.segment_valid(x, y) for x, y in zip(a, b, strict=True)])
    ref = chk.check(np.stack([a, b], axis=1)).valid
    assert (fast == ref).all()
    assert 0.05 < fast.mean() < 0.95


def _brute_force(vc, trajs):
    """The reference verdict: every configuration `densify` enumerates, each tested in float64 with
    the analytic distances (no grid, no band, no early exit)."""
    t = torch.as_tensor(trajs, dtype=torch.float64)
    pts, idx = vc.densify(t)
    flags = [vc._flags(pts[i:i + 8192], 0.0) for i in range(0, len(pts), 8192)]
    ob, se, ws, _ = (torch.cat(f) for f in zip(*flags, strict=True))
    colliding = torch.zeros(len(t), dtype=torch.long).index_add_(0, idx, (ob | se | ws).long())
    return (vc.within_limits(t).all(dim=-1) & (colliding == 0)).numpy(), colliding.numpy(), len(pts)


def _trajectory_families(robot, n, N, rng):
    """Straight lines between a random configuration and a nearby one, resampled to N, half of them
    with waypoint noise (at N ≤ 64 also large noise): valid and invalid paths near and far from
    boundaries."""
    step = 0.6 if robot.dof > 3 else 0.3
    a = robot.sample_uniform(n, rng)
    b = a + rng.uniform(-step, step, size=a.shape)
    trajs = np.linspace(a, b, N, axis=1)
    sigma = rng.choice([0.0, 0.002] + ([0.05] if N <= 64 else []), size=(n, 1, 1))
    return trajs + sigma * rng.normal(size=trajs.shape)


@pytest.mark.parametrize("name", ["dense2d", "warehouse"])
def test_early_verdicts_match_brute_force(name):
    """Coarse-to-fine checking with early exit, float32 with the float64 band, and the exhaustive
    mode all give the brute-force verdict; the exhaustive mode also its counts. 2,000 trajectories
    per robot over N ∈ {3, 17, 64, 1024}."""
    vc = _checker(name)
    rng = np.random.default_rng(11)
    n_valid = n_total = 0
    for N, n in ((3, 1000), (17, 600), (64, 300), (1024, 100)):
        trajs = _trajectory_families(vc.robot, n, N, rng)
        expected, colliding, n_configs = _brute_force(vc, trajs)
        early = vc.check(trajs)
        full = vc.check(trajs, exhaustive=True)
        assert (early.valid == expected).all(), f"N={N}"
        assert (full.valid == expected).all(), f"N={N}"
        assert full.n_checked.sum() == n_configs and (full.n_colliding == colliding).all()
        assert early.reason == full.reason or all(  # early exit may see another class first
            (e == "valid") == (f == "valid") for e, f in zip(early.reason, full.reason, strict=True))
        assert early.n_checked.sum() <= n_configs
        n_valid += int(expected.sum())
        n_total += len(expected)
    assert 200 <= n_valid <= n_total - 200, "the families must mix valid and invalid paths"


def test_float32_band_covers_the_round_off():
    """Configurations within FLOAT32_BAND of a boundary are settled in float64. The band is sound when
    the float32 clearances err by far less than it: measured on random Panda configurations (sphere
    centres) and on their obstacle, workspace and self clearances."""
    env = get_env("warehouse")
    vc = _checker("warehouse")
    q = torch.as_tensor(env.robot.sample_uniform(4000, np.random.default_rng(5)))
    kin = env.robot.kinematics
    c32, c64 = kin.centres_by_axis(q.float()), kin.centres_by_axis(q)
    assert (c32.double() - c64).abs().max() < FLOAT32_BAND / 100
    m32 = vc._obstacle_margin(c32, 0.0)
    m64 = vc._obstacle_margin(c64, 0.0)
    assert (m32.double() - m64).abs().max() < FLOAT32_BAND / 50
    s32, s64 = env.robot.self_margin(c32, torch.float32), env.robot.self_margin(c64, torch.float64)
    assert (s32.double() - s64).abs().max() < FLOAT32_BAND / 50
    # and the band is exercised: the verdicts of config_flags equal the float64 ones
    ob, se, ws = vc.config_flags(q)
    ob64, se64, ws64, _ = vc._flags(q, 0.0)
    assert torch.equal(ob, ob64) and torch.equal(se, se64) and torch.equal(ws, ws64)


def test_grid_and_analytic_paths_agree():
    """The tabulated-SDF path (large batches) and the analytic one (small batches) give the same flags."""
    env = get_env("spheres3d")
    q = torch.as_tensor(env.robot.sample_uniform(6000, np.random.default_rng(8)))
    grid = ValidityChecker(env, "train").config_flags(q)
    analytic = ValidityChecker(env, "train", chunk=1000)
    flags = [analytic.config_flags(q[i:i + 1000]) for i in range(0, 6000, 1000)]
    assert analytic._grid is None  # below GRID_MIN_CONFIGS per call: never built
    for a, b in zip(grid, (torch.cat(f) for f in zip(*flags, strict=True)), strict=True):
        assert torch.equal(a, b)


def test_early_exit_stops_at_the_first_failing_level():
    """In a batch large enough for coarse-to-fine checking, paths whose first waypoint collides are
    settled by the first level (their two endpoints); the exhaustive mode checks all of them. Small
    batches are checked in one pass (the same verdict)."""
    vc = _checker("dense2d")
    traj = _line(DISC0, DISC0 + [0.5, 0.0], 64)
    batch = np.stack([traj] * 40)  # ~4,000 configurations: above ONE_PASS_CONFIGS
    early, full = vc.check(batch), vc.check(batch, exhaustive=True)
    assert early.reason == full.reason == ["obstacle"] * 40
    assert (early.n_checked == 2).all() and (full.n_checked > 64).all()
    assert vc.check(traj).reason == ["obstacle"]
    out = traj.copy()
    out[3] = [1.5, 0.0]  # outside the joint limits: no geometric check at all
    assert vc.check(out).n_checked[0] == 0 and vc.check(out).reason == ["limits"]
