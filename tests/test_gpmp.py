"""Tests of the GTSAM GPMP core (fsdbench.gpmp)."""

from __future__ import annotations

import time

import numpy as np
import pytest

gtsam = pytest.importorskip("gtsam")
torch = pytest.importorskip("torch")

from fsdbench import gpmp  # noqa: E402
from fsdbench.geometry.validity import ValidityChecker, collision_cost  # noqa: E402
from fsdbench.registry import get_env  # noqa: E402


def test_gp_prior_factor_matches_closed_form():
    """The LinearContainerFactor GP prior reports ½ eᵀQ⁻¹e, e = x_j − Φ x_i, for the
    constant-velocity Φ and Q written out by hand."""
    dof, dt, sigma = 3, 0.3, 0.7
    Qc = sigma**2 * np.eye(dof)
    eye, zero = np.eye(dof), np.zeros((dof, dof))
    Phi = np.block([[eye, dt * eye], [zero, eye]])
    Q = np.block([[dt**3 / 3 * Qc, dt**2 / 2 * Qc], [dt**2 / 2 * Qc, dt * Qc]])
    rng = np.random.default_rng(0)
    x_i, x_j = rng.normal(size=2 * dof), rng.normal(size=2 * dof)
    e = x_j - Phi @ x_i
    expected = 0.5 * e @ np.linalg.inv(Q) @ e

    factor = gpmp.gp_prior_factor(1, 2, dt, sigma**2, dof)
    values = gtsam.Values()
    values.insert(1, x_i)
    values.insert(2, x_j)
    assert factor.error(values) == pytest.approx(expected, rel=1e-10)
    assert gpmp.gp_prior_error(x_i, x_j, dt, Qc) == pytest.approx(expected, rel=1e-10)
    # the whitener: RᵀR = Q⁻¹, R upper triangular, and the closed-form Q⁻¹ blocks
    Phi2, Q2, R = gpmp.gp_prior_matrices(dt, sigma**2, dof)
    np.testing.assert_allclose(Phi2, Phi)
    np.testing.assert_allclose(Q2, Q)
    np.testing.assert_allclose(R.T @ R, np.linalg.inv(Q), rtol=1e-9)
    np.testing.assert_allclose(np.tril(R, -1), 0.0)
    np.testing.assert_allclose(R.T @ R, np.kron([[12 / dt**3, -6 / dt**2], [-6 / dt**2, 4 / dt]], eye) / sigma**2,
                               rtol=1e-9)
    # exact away from its (zero) linearisation point too
    x_i2, x_j2 = 10 * rng.normal(size=2 * dof), 10 * rng.normal(size=2 * dof)
    values.update(1, x_i2)
    values.update(2, x_j2)
    assert factor.error(values) == pytest.approx(gpmp.gp_prior_error(x_i2, x_j2, dt, Qc), rel=1e-10)
    # a trajectory with constant velocity has zero GP error
    v = rng.normal(size=dof)
    q0 = rng.normal(size=dof)
    values2 = gtsam.Values()
    values2.insert(1, np.concatenate([q0, v]))
    values2.insert(2, np.concatenate([q0 + dt * v, v]))
    assert factor.error(values2) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("robot", ["pointmass", "panda"])
def test_residual_jacobians_match_finite_differences(robot):
    env = get_env("dense2d" if robot == "pointmass" else "spheres3d")
    # large margins so that obstacle, workspace, self and limit hinges are active
    cfg = gpmp.GPMPConfig.for_robot(robot, obst_eps=0.3, self_eps=0.3, limits_eps=0.3)
    res = gpmp.Residuals(env, "extra", cfg)
    q = env.robot.sample_uniform(4, np.random.default_rng(2)) * 0.97
    r, J = res(q)
    assert r.shape == (4, res.m) and J.shape == (4, res.m, env.robot.dof)
    assert (r > 0).sum() > 4
    h = 1e-6
    for i in range(len(q)):
        for j in range(env.robot.dof):
            dq = np.zeros(env.robot.dof)
            dq[j] = h
            fd = (res(q[i:i + 1] + dq, False)[0][0] - res(q[i:i + 1] - dq, False)[0][0]) / (2 * h)
            np.testing.assert_allclose(J[i, :, j], fd, atol=1e-6)
    if robot == "panda":  # same sphere centres and self-clearances as the robot model
        qt = torch.as_tensor(q, dtype=torch.float64)
        c, _ = res.kinematics(qt)
        np.testing.assert_allclose(c.numpy(), env.robot.spheres(qt.float()).double().numpy(), atol=1e-5)
        sd = env.robot.self_collision_distance(qt.float()).double().numpy()
        np.testing.assert_allclose(r[:, res.layout["self"]], np.maximum(0.0, cfg.self_eps - sd), atol=1e-5)


def test_refinement_clears_a_disc_and_keeps_endpoints():
    """A straight line through a Simple2D disc: GPMP lowers its summed collision cost to zero and the
    result is valid. Endpoints are held by the start/goal priors (σ = 1e-5), not overwritten:
    they move by less than 1e-3."""
    env = get_env("simple2d")
    c = np.array(env.fixed.spheres[10].center)
    q_s, q_g = c + np.array([-0.3, 0.0]), c + np.array([0.3, 0.06])
    cfg = gpmp.GPMPConfig.for_robot("pointmass", snap_endpoints=False)
    init = gpmp.straight_line(q_s, q_g, cfg.n_support)
    out = gpmp.optimize(env, "train", q_s, q_g, init, cfg)
    cost0 = float(collision_cost(env, "train", torch.as_tensor(init)).sum())
    cost1 = float(collision_cost(env, "train", torch.as_tensor(out.positions)).sum())
    print(f"simple2d n=64: {out.seconds * 1e3:.0f} ms, {out.iterations} LM iterations, "
          f"cost {cost0:.3f} -> {cost1:.4f}")
    assert cost0 > 1.0 and cost1 < 1e-3 < cost0
    assert out.final_error < out.initial_error
    assert np.abs(out.positions[0] - q_s).max() < 1e-3
    assert np.abs(out.positions[-1] - q_g).max() < 1e-3
    assert np.abs(out.velocities[[0, -1]]).max() < 1e-2
    checker = ValidityChecker(env, "train")
    assert not checker.check(init).valid[0]
    assert checker.check(out.positions).valid[0]
    # default snap_endpoints writes the endpoints exactly
    snapped = gpmp.optimize(env, "train", q_s, q_g, init, gpmp.GPMPConfig.for_robot("pointmass"))
    np.testing.assert_array_equal(snapped.positions[[0, -1]], np.stack([q_s, q_g]))


def test_panda_smoke():
    env = get_env("spheres3d")
    robot = env.robot
    checker = ValidityChecker(env, "train")
    rng = np.random.default_rng(5)
    while True:
        q = robot.sample_uniform(2, rng)
        if checker.configs_valid(q).all() and np.linalg.norm(q[0] - q[1]) > robot.start_goal_threshold:
            break
    cfg = gpmp.GPMPConfig.for_robot("panda", max_iters=30)
    init = gpmp.straight_line(q[0], q[1], 64)
    t0 = time.perf_counter()
    out = gpmp.optimize(env, "train", q[0], q[1], init, cfg)
    print(f"panda n=64: {time.perf_counter() - t0:.2f} s, {out.iterations} LM iterations, "
          f"{out.linearizations} residual passes, error {out.initial_error:.3g} -> {out.final_error:.3g}")
    assert out.positions.shape == (64, 7) and out.velocities.shape == (64, 7)
    assert np.isfinite(out.positions).all() and np.isfinite(out.velocities).all()
    assert out.final_error <= out.initial_error
    np.testing.assert_array_equal(out.positions[[0, -1]], q)


def test_prior_samples_have_the_gp_covariance():
    """sample_prior_initialisations: mean = constant-velocity straight line, covariance = inverse of
    the start/GP/goal precision AᵀKA (checked against a dense construction)."""
    cfg = gpmp.GPMPConfig.for_robot("pointmass")
    n, q_s, q_g = 6, np.array([0.0, -0.5]), np.array([1.0, 0.5])
    pos, vel = gpmp.sample_prior_initialisations(q_s, q_g, n, 40000, cfg, np.random.default_rng(0),
                                                 return_velocities=True)
    assert pos.shape == vel.shape == (40000, n, 2)
    np.testing.assert_array_equal(pos[:, 0], np.broadcast_to(q_s, (40000, 2)))
    np.testing.assert_array_equal(pos[:, -1], np.broadcast_to(q_g, (40000, 2)))
    dt = cfg.duration / (n - 1)
    Phi, _, R = gpmp.gp_prior_matrices(dt, cfg.sigma_gp_init**2, 1)
    rows = [np.hstack([np.eye(2) / cfg.sigma_start_init, np.zeros((2, 2 * n - 2))])]
    for i in range(n - 1):
        r = np.zeros((2, 2 * n))
        r[:, 2 * i:2 * i + 2], r[:, 2 * i + 2:2 * i + 4] = R @ Phi, -R
        rows.append(r)
    rows.append(np.hstack([np.zeros((2, 2 * n - 2)), np.eye(2) / cfg.sigma_goal_init]))
    A = np.vstack(rows)
    cov = np.linalg.inv(A.T @ A)
    x = np.stack([pos[..., 1], vel[..., 1]], axis=-1).reshape(len(pos), -1)  # second DOF
    emp = np.cov(x.T)
    np.testing.assert_allclose(emp[2:-2, 2:-2], cov[2:-2, 2:-2], atol=0.1 * np.abs(cov).max())
    np.testing.assert_allclose(pos.mean(0), gpmp.straight_line(q_s, q_g, n), atol=0.01)
