"""The GPMP core: GPMP2-style trajectory optimisation on a GTSAM factor graph.

Used by the dataset pipeline (refining initial paths into training trajectories) and by the GPMP
planner. One graph holds, for every trajectory, n support states x_i = [q_i, q̇_i] (one
`gtsam.Vector` key per state, dimension 2·dof) with

* constant-velocity GP prior factors between consecutive states: e = x_{i+1} − Φ x_i,
  Φ = [[I, dt·I], [0, I]], Q = [[dt³/3·Q_c, dt²/2·Q_c], [dt²/2·Q_c, dt·Q_c]], Q_c = σ_gp²·I. Each is
  a `LinearContainerFactor` around a pre-whitened `JacobianFactor(k_i, R·Φ, k_{i+1}, −R, 0)` with
  RᵀR = Q⁻¹ (linear, so exact at any values; dependencies.md §3);
* start and goal priors [q_s, 0] and [q_g, 0] (isotropic σ_start_goal);
* collision factors on the interior states 1..n−2: per collision sphere a hinge
  max(0, ε + r − sdf(centre)) on the obstacles, per sphere the sum over the workspace faces of
  max(0, ε + r − distance to the face), and for the Panda a hinge max(0, ε_self − clearance) per
  self-collision sphere pair (the pairs of `Panda.self_collision_distance`);
* joint-limit hinges max(0, q_lower + ε_lim − q) + max(0, q − q_upper + ε_lim) per joint.

The collision and limit residuals of one state depend only on its own q. They are computed for all
states of all trajectories at once, with analytic Jacobians (identity for the point mass; the
revolute-joint geometric Jacobian ∂c/∂q_j = z_j × (c − o_j) for the Panda; forward-mode autograd
for any other robot; autograd of the SDF with respect to the sphere centres), in one batched torch
pass per linearisation point. Every state's `CustomFactor` reads its slice from a shared cache that
is refreshed whenever the state's q differs from the cached one (`_CollisionCache`).

Parameters (`GPMPConfig.for_robot`) follow the reference's per-environment GPMP2 parameters
(mpd-reference.md §7.2): point mass σ_gp = 1e-2, σ_start = σ_goal = 1e-5, σ_coll = 1e-5; Panda
σ_gp = 1e-1, σ_coll = 1e-4. One deviation: the Panda's start/goal sigma is 1e-5, not the
reference's 1e-3, because with 1e-3 the collision hinges on the neighbouring states drag the
endpoints (docs/decisions.md: gpmp-defaults). The hinge margin ε is the
dataset-generation cutoff c (0.02 point mass, 0.05 Panda; mpd-reference.md §2.1), added to each
sphere radius as in the reference's collision fields (environments.md §9.1); joint-limit sigmas
(1e-5 / 1e-4, as σ_coll) and the self-collision clearance (0.01) are this module's choices.

Optimiser: Levenberg–Marquardt with Marquardt (diagonal) damping and GTSAM's λ schedule and
stopping rules, or Gauss–Newton, iterated from Python over GTSAM's linearisation and sparse
elimination (see `_Problem.solve` for why not GTSAM's optimiser classes). Stopping: relative error
decrease < 1e-3 or `max_iters` (100). The reference instead runs 500 damped Gauss–Newton steps of
step size 0.1 to 1; the looser tolerance costs no validity (docs/decisions.md: gpmp-defaults).

Time step: dt = duration/(n − 1) by default, so the n support points span exactly `duration`
(5 s). MPD's data generation uses dt = duration/n (5/64 for n = 64, i.e. the 64 points span
4.92 s); pass `dt=5/64` to reproduce that exactly.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field, replace

import numpy as np

from fsdbench.env import Environment, check_setting
from fsdbench.errors import UserError
from fsdbench.geometry.primitives import signed_distance

OPTIMIZERS = ("lm", "gn")


# ---- configuration ------------------------------------------------------------------------------
@dataclass
class GPMPConfig:
    n_support: int = 64
    duration: float = 5.0
    dt: float | None = None  # None: duration / (n_support - 1)
    sigma_gp: float = 1e-2  # Q_c = sigma_gp^2 I
    sigma_start_goal: float = 1e-5
    sigma_obst: float = 1e-5
    obst_eps: float = 0.02  # hinge margin added to each sphere radius (the reference's cutoff c)
    workspace: bool = True  # hinges on the workspace faces (same sigma and margin as obstacles)
    self_collision: bool = True  # Panda only
    sigma_self: float | None = None  # None: sigma_obst
    self_eps: float = 0.01  # required sphere-pair clearance
    sigma_limits: float = 1e-5
    limits_eps: float = 1e-3  # joint-limit hinge starts this far inside the limits
    max_iters: int = 100  # LM/GN iterations (linearisations); rejected LM trials are not counted
    optimizer: str = "lm"  # 'lm' (Levenberg-Marquardt) or 'gn' (Gauss-Newton)
    relative_error_tol: float = 1e-3
    absolute_error_tol: float = 1e-5
    lambda_initial: float = 1e-5
    lambda_upper_bound: float = 1e12
    snap_endpoints: bool = True  # write q_start / q_goal exactly into the returned positions
    # GP prior used to sample initialisations (sample_prior_initialisations)
    sigma_gp_init: float = 0.2
    sigma_start_init: float = 1e-4
    sigma_goal_init: float = 1e-4

    @classmethod
    def for_robot(cls, robot_name: str, **overrides) -> GPMPConfig:
        """The reference's GPMP2 parameters for 'pointmass' or 'panda' (mpd-reference.md §7.2)."""
        if robot_name == "pointmass":
            base = dict(sigma_gp=1e-2, sigma_start_goal=1e-5, sigma_obst=1e-5, obst_eps=0.02,
                        sigma_limits=1e-5, limits_eps=1e-3, sigma_gp_init=0.2,
                        sigma_start_init=1e-4, sigma_goal_init=1e-4)
        elif robot_name == "panda":
            base = dict(sigma_gp=1e-1, sigma_start_goal=1e-5, sigma_obst=1e-4, obst_eps=0.05,
                        sigma_limits=1e-4, limits_eps=1e-3, self_eps=0.01, sigma_gp_init=0.1,
                        sigma_start_init=1e-4, sigma_goal_init=1e-4)
        else:
            raise UserError(f"no GPMP defaults for robot '{robot_name}'; valid: pointmass, panda")
        base.update(overrides)
        return cls(**base)

    @classmethod
    def for_env(cls, env: Environment, **overrides) -> GPMPConfig:
        return cls.for_robot(env.robot_name, **overrides)

    @property
    def time_step(self) -> float:
        return float(self.dt) if self.dt is not None else self.duration / (self.n_support - 1)

    def validate(self) -> GPMPConfig:
        if self.n_support < 3:
            raise UserError(f"GPMP needs at least 3 support points, got {self.n_support}")
        if self.optimizer not in OPTIMIZERS:
            raise UserError(f"unknown GPMP optimizer '{self.optimizer}'; valid: {', '.join(OPTIMIZERS)}")
        for name in ("sigma_gp", "sigma_start_goal", "sigma_obst", "sigma_limits", "duration"):
            if not getattr(self, name) > 0:
                raise UserError(f"GPMPConfig.{name} must be positive")
        return self


@dataclass
class GPMPResult:
    """Optimised trajectories. From `optimize`: positions/velocities [n, dof] and scalars; from
    `optimize_many`: [B, n, dof] and per-trajectory arrays [B]."""

    positions: np.ndarray
    velocities: np.ndarray
    iterations: int | np.ndarray
    initial_error: float | np.ndarray
    final_error: float | np.ndarray
    seconds: float
    linearizations: int = 0  # batched residual/Jacobian evaluations (cache refreshes)
    extra: dict = field(default_factory=dict)


# ---- GP prior -----------------------------------------------------------------------------------
def _qc_matrix(Qc, dof: int | None = None) -> np.ndarray:
    Qc = np.asarray(Qc, dtype=np.float64)
    if Qc.ndim == 0:
        if dof is None:
            raise ValueError("a scalar Qc needs dof")
        return float(Qc) * np.eye(dof)
    return Qc


def gp_prior_matrices(dt: float, Qc, dof: int | None = None):
    """Φ [2d, 2d], Q [2d, 2d] and the whitener R (upper triangular, RᵀR = Q⁻¹) of the
    constant-velocity (white-noise-on-acceleration) GP prior over one step dt. Qc: scalar·I or [d, d]."""
    Qc = _qc_matrix(Qc, dof)
    d = Qc.shape[0]
    eye = np.eye(d)
    Phi = np.block([[eye, dt * eye], [np.zeros((d, d)), eye]])
    Q = np.block([[dt**3 / 3 * Qc, dt**2 / 2 * Qc], [dt**2 / 2 * Qc, dt * Qc]])
    Qinv = np.kron(np.array([[12 / dt**3, -6 / dt**2], [-6 / dt**2, 4 / dt]]), np.linalg.inv(Qc))
    R = np.linalg.cholesky(Qinv).T  # Qinv = L Lᵀ, R = Lᵀ  ⇒  RᵀR = Qinv
    return Phi, Q, R


def gp_prior_error(x_i, x_j, dt: float, Qc) -> float:
    """½ eᵀ Q⁻¹ e with e = x_j − Φ x_i: the error GTSAM reports for the GP prior factor."""
    x_i, x_j = np.asarray(x_i, dtype=np.float64), np.asarray(x_j, dtype=np.float64)
    Phi, Q, _ = gp_prior_matrices(dt, Qc, len(x_i) // 2)
    e = x_j - Phi @ x_i
    return 0.5 * float(e @ np.linalg.solve(Q, e))


def gp_prior_factor(key_i: int, key_j: int, dt: float, Qc, dof: int | None = None):
    """The GP prior as a LinearContainerFactor of the pre-whitened JacobianFactor
    ‖R·Φ·x_i − R·x_j‖² (linearisation point 0, so its error is exactly ½ eᵀQ⁻¹e at any values)."""
    Phi, _, R = gp_prior_matrices(dt, Qc, dof)
    return _gp_factor_from(key_i, key_j, R @ Phi, -R)


def _gp_factor_from(key_i, key_j, A1, A2):
    import gtsam

    n = A1.shape[0]
    jf = gtsam.JacobianFactor(key_i, A1, key_j, A2, np.zeros(n), gtsam.noiseModel.Unit.Create(n))
    lin = gtsam.Values()
    lin.insert(key_i, np.zeros(n))
    lin.insert(key_j, np.zeros(n))
    return gtsam.LinearContainerFactor(jf, lin)


# ---- collision / limit residuals ----------------------------------------------------------------
class Residuals:
    """Batched hinge residuals r(q) [M, m] and Jacobians ∂r/∂q [M, m, dof] for one environment,
    setting and configuration. Rows: obstacle per sphere, workspace per sphere, self per pair
    (Panda), limits per joint (`layout`)."""

    def __init__(self, env: Environment, setting: str, config: GPMPConfig):
        from fsdbench.runtime import torch_setup

        torch = torch_setup()
        check_setting(setting)
        self.torch = torch
        self.env, self.robot, self.cfg = env, env.robot, config
        self.dtype = torch.float64
        dt = self.dtype
        robot = self.robot
        self.dof = robot.dof
        self.obst = env.obstacles(setting).tensors(dt)
        self.has_obst = len(env.obstacles(setting)) > 0
        self.radii = torch.as_tensor(robot.sphere_radii, dtype=dt)
        self.S = len(robot.sphere_radii)
        lo, hi = env.workspace_arrays()
        self.ws_lo, self.ws_hi = torch.as_tensor(lo, dtype=dt), torch.as_tensor(hi, dtype=dt)
        self.q_lo = torch.as_tensor(robot.q_lower, dtype=dt)
        self.q_hi = torch.as_tensor(robot.q_upper, dtype=dt)
        self.kind = robot.name if robot.name in ("pointmass", "panda") else "generic"
        if self.kind == "panda":
            self._setup_panda()
        self.use_self = bool(config.self_collision and self.kind == "panda")
        self.P = len(self.pair_a) if self.use_self else 0
        blocks = [("obstacle", self.S if self.has_obst else 0), ("workspace", self.S if config.workspace else 0),
                  ("self", self.P), ("limits", self.dof)]
        self.layout = {}
        start = 0
        for name, size in blocks:
            self.layout[name] = slice(start, start + size)
            start += size
        self.m = start
        self.sigmas = self.sigma_vector(config)

    def sigma_vector(self, config: GPMPConfig) -> np.ndarray:
        """Per-row sigmas [m] of the residual vector for a configuration's sigma values."""
        s_self = config.sigma_self if config.sigma_self is not None else config.sigma_obst
        sig = np.empty(self.m)
        sig[self.layout["obstacle"]] = config.sigma_obst
        sig[self.layout["workspace"]] = config.sigma_obst
        sig[self.layout["self"]] = s_self
        sig[self.layout["limits"]] = config.sigma_limits
        return sig

    def _setup_panda(self):
        from fsdbench.geometry.robots import PANDA_BASE_SPHERES, PANDA_SPHERES

        torch, dt = self.torch, self.dtype
        # Frames: link1..link7 carry joint axes 1..7 (every URDF joint axis is z of its child frame);
        # the sphere frames are link2..link7 and the hand (fixed to link7).
        self.frames = tuple(f"panda_link{j}" for j in range(1, 8)) + ("panda_hand",)
        # A private float64 copy of the kinematic chain: pytorch-kinematics' Chain.to() converts in
        # place, so converting the robot's shared chain would change its dtype for other users.
        self.chain = copy.deepcopy(self.robot.chain).to(dtype=dt)
        self.frame_ids = self.chain.get_frame_indices(*self.frames)
        fidx = [self.frames.index(link) for link, _, _ in PANDA_SPHERES]
        self.sphere_frame = torch.tensor(fidx)
        self.sphere_off = torch.tensor([off for _, off, _ in PANDA_SPHERES], dtype=dt)
        n_joints = [7 if link == "panda_hand" else int(link[-1]) for link, _, _ in PANDA_SPHERES]
        self.joint_mask = (torch.arange(7)[None, :] < torch.tensor(n_joints)[:, None]).to(dt)  # [S, 7]
        links = [link for link, _, _ in PANDA_SPHERES]

        def ids(*names):
            return [i for i, link in enumerate(links) if link in names]

        S = len(links)
        base = list(range(S, S + len(PANDA_BASE_SPHERES)))
        upper, link2, link4 = ids("panda_hand", "panda_link6", "panda_link5"), ids("panda_link2"), ids("panda_link4")
        # Same pair order as Panda._self_pair_terms: upper x link2, upper x base, link4 x base.
        pairs = [(a, b) for a in upper for b in link2] + [(a, b) for a in upper for b in base] + \
                [(a, b) for a in link4 for b in base]
        self.pair_a = torch.tensor([a for a, _ in pairs])
        self.pair_b = torch.tensor([b for _, b in pairs])
        self.base_c = torch.tensor([c for c, _ in PANDA_BASE_SPHERES], dtype=dt)
        self.radii_ext = torch.cat([torch.as_tensor(self.robot.sphere_radii, dtype=dt),
                                    torch.tensor([r for _, r in PANDA_BASE_SPHERES], dtype=dt)])

    # kinematics ----------------------------------------------------------------------------------
    def kinematics(self, q):
        """Sphere centres c [M, S, D] (torch, float64) and what `sphere_jacobian` needs."""
        torch = self.torch
        if self.kind == "pointmass":
            return q[:, None, :], None
        if self.kind == "panda":
            fk = self.chain.forward_kinematics(q, frame_indices=self.frame_ids)
            mats = torch.stack([fk[f].get_matrix() for f in self.frames], dim=1)  # [M, 8, 4, 4]
            fm = mats[:, self.sphere_frame]  # [M, S, 4, 4]
            c = (fm[..., :3, :3] @ self.sphere_off[..., None])[..., 0] + fm[..., :3, 3]
            return c, (mats[:, :7, :3, 2], mats[:, :7, :3, 3])  # joint axes z_j, origins o_j [M, 7, 3]
        return self._generic_kinematics(q)

    def sphere_jacobian(self, c, kin, mi, si):
        """∂c/∂q [K, D, dof] for the (configuration, sphere) index pairs (mi, si)."""
        torch = self.torch
        if self.kind == "pointmass":
            D = c.shape[-1]
            return torch.eye(D, dtype=c.dtype).expand(len(mi), D, D)
        if self.kind == "panda":
            z, o = kin
            lever = c[mi, si][:, None, :] - o[mi]  # [K, 7, 3]
            J = torch.linalg.cross(z[mi], lever, dim=-1) * self.joint_mask[si][..., None]  # [K, 7, 3]
            return J.transpose(-1, -2)
        return kin[mi, si]

    def _generic_kinematics(self, q):
        """Forward-mode autograd over the robot's `spheres`, one dual tangent per joint."""
        import torch.autograd.forward_ad as fwAD

        torch = self.torch
        M, dof = q.shape
        qr = q[:, None, :].expand(M, dof, dof).reshape(-1, dof)
        tan = torch.eye(dof, dtype=q.dtype).expand(M, dof, dof).reshape(-1, dof)
        with fwAD.dual_level():
            out = self.robot.spheres(fwAD.make_dual(qr, tan))
            primal, tangent = fwAD.unpack_dual(out)
        S, D = primal.shape[-2:]
        return primal.reshape(M, dof, S, D)[:, 0], tangent.reshape(M, dof, S, D).permute(0, 2, 3, 1)

    # residuals ---------------------------------------------------------------------------------
    def __call__(self, q_np: np.ndarray, jacobian: bool = True, state_jacobian: bool = False):
        """Residuals [M, m] and (optionally) Jacobians as float64 numpy arrays: ∂r/∂q [M, m, dof],
        or with state_jacobian ∂r/∂[q, q̇] [M, m, 2·dof] (zero velocity columns). Jacobian rows are
        formed only for active hinges."""
        torch = self.torch
        cfg = self.cfg
        q = torch.as_tensor(np.ascontiguousarray(q_np), dtype=self.dtype)
        M = q.shape[0]
        res = torch.zeros(M, self.m, dtype=self.dtype)
        jac_full = torch.zeros(M, self.m, (2 if state_jacobian else 1) * self.dof, dtype=self.dtype) \
            if jacobian else None
        jac = jac_full[..., :self.dof] if jacobian else None
        with torch.no_grad():
            c, kin = self.kinematics(q)
        r_eff = self.radii + cfg.obst_eps

        def put_rows(block, mi, si, dh_dc, rows=None):
            """jac[mi, block row] = ∂h/∂c · ∂c/∂q for hinge rows of sphere si."""
            Jk = self.sphere_jacobian(c, kin, mi, si)
            row = self.layout[block].start + (si if rows is None else rows)
            jac[mi, row] = (dh_dc[:, :, None] * Jk).sum(1)

        if self.has_obst:
            need_grad = jacobian
            with torch.enable_grad():
                cg = c.detach().requires_grad_(need_grad)
                sd = signed_distance(cg, self.obst)
                h = r_eff - sd.detach()
                active = h > 0
                g = torch.autograd.grad(sd.sum(), cg)[0] if need_grad and bool(active.any()) else None
            res[:, self.layout["obstacle"]] = torch.where(active, h, 0.0)
            if g is not None:
                mi, si = active.nonzero(as_tuple=True)
                put_rows("obstacle", mi, si, -g[mi, si])
        if cfg.workspace:
            h_lo = r_eff[:, None] - (c - self.ws_lo)  # [M, S, D]
            h_hi = r_eff[:, None] - (self.ws_hi - c)
            h = h_lo.clamp(min=0).sum(-1) + h_hi.clamp(min=0).sum(-1)
            res[:, self.layout["workspace"]] = h
            if jacobian and bool((h > 0).any()):
                mi, si = (h > 0).nonzero(as_tuple=True)
                dh_dc = -(h_lo[mi, si] > 0).to(self.dtype) + (h_hi[mi, si] > 0).to(self.dtype)
                put_rows("workspace", mi, si, dh_dc)
        if self.use_self:
            c_ext = torch.cat([c, self.base_c.expand(M, -1, -1)], dim=1)
            diff = c_ext[:, self.pair_a] - c_ext[:, self.pair_b]  # [M, P, 3]
            dist = torch.linalg.vector_norm(diff, dim=-1)
            clear = dist - self.radii_ext[self.pair_a] - self.radii_ext[self.pair_b]
            h = cfg.self_eps - clear
            active = h > 0
            sl = self.layout["self"]
            res[:, sl] = torch.where(active, h, 0.0)
            if jacobian and bool(active.any()):
                # ∂h/∂q = −u·(∂c_a/∂q − ∂c_b/∂q); the base-column spheres (index ≥ S) are fixed
                mi, pi = active.nonzero(as_tuple=True)
                u = diff[mi, pi] / dist[mi, pi].clamp(min=1e-12)[:, None]  # [K, 3]
                a, b = self.pair_a[pi], self.pair_b[pi]
                Ja = self.sphere_jacobian(c, kin, mi, a)
                Jb = self.sphere_jacobian(c, kin, mi, b.clamp(max=self.S - 1)) * (b < self.S)[:, None, None]
                jac[mi, sl.start + pi] = -(u[:, :, None] * (Ja - Jb)).sum(1)
        lo = self.q_lo + cfg.limits_eps
        hi = self.q_hi - cfg.limits_eps
        sl = self.layout["limits"]
        below, above = lo - q, q - hi
        res[:, sl] = below.clamp(min=0) + above.clamp(min=0)
        if jacobian:
            jac[:, sl] = torch.diag_embed(-(below > 0).to(self.dtype) + (above > 0).to(self.dtype))
        return res.cpu().numpy(), (jac_full.cpu().numpy() if jacobian else None)


_RESIDUALS: dict = {}


def residuals_for(env: Environment, setting: str, config: GPMPConfig) -> Residuals:
    """A `Residuals` shared by calls with the same environment, setting and hinge parameters (its
    set-up, e.g. the Panda's float64 kinematic chain, is then paid once)."""
    key = (id(env), setting, config.obst_eps, config.workspace, config.self_collision, config.self_eps,
           config.limits_eps)
    hit = _RESIDUALS.get(key)
    if hit is None or hit.env is not env:
        if len(_RESIDUALS) > 16:
            _RESIDUALS.clear()
        hit = _RESIDUALS[key] = Residuals(env, setting, config)
    return hit


class _CollisionCache:
    """Residuals and state-space Jacobians of all collision factors (one per interior state) from
    one batched `Residuals` call per refresh. A state's residual depends only on its own q, so its
    cached slice stays valid while its q equals the cached one: a refresh happens once per new
    linearisation point, on the first factor that sees a changed state."""

    def __init__(self, residuals: Residuals, keys: list[int], sigmas: np.ndarray):
        self.residuals, self.dof = residuals, residuals.dof
        self.keys = list(keys)
        self.index = {k: i for i, k in enumerate(self.keys)}
        self.sigmas = sigmas
        self.q = self.res = self.jac = None
        self.refreshes, self.seconds = 0, 0.0

    def refresh(self, values):
        t0 = time.perf_counter()
        Q = np.stack([values.atVector(k)[:self.dof] for k in self.keys])
        self.res, self.jac = self.residuals(Q, state_jacobian=True)
        self.q = Q
        self.refreshes += 1
        self.seconds += time.perf_counter() - t0

    def lookup(self, values, key: int):
        i = self.index[key]
        if self.q is None or not np.array_equal(values.atVector(key)[:self.dof], self.q[i]):
            self.refresh(values)
        return self.res[i], self.jac[i]

    def factor(self, key: int):
        import gtsam

        def cb(this, values, H):
            r, J = self.lookup(values, key)
            if H is not None:
                H[0] = J
            return r
        return gtsam.CustomFactor(gtsam.noiseModel.Diagonal.Sigmas(self.sigmas), [key], cb)


# ---- optimisation -------------------------------------------------------------------------------
def _key(b: int, i: int, n: int) -> int:
    import gtsam

    return gtsam.symbol("x", b * n + i)


def _default_velocities(positions: np.ndarray, dt: float) -> np.ndarray:
    """Central differences, zero velocity at the endpoints. positions [..., n, dof]."""
    v = np.zeros_like(positions)
    v[..., 1:-1, :] = (positions[..., 2:, :] - positions[..., :-2, :]) / (2 * dt)
    return v


def optimize_many(env: Environment, setting: str, q_starts, q_goals, init_positions,
                  config: GPMPConfig | None = None, init_velocities=None, joint: bool = False,
                  residuals: Residuals | None = None) -> GPMPResult:
    """Optimise B trajectories. init_positions [B, n, dof]; q_starts/q_goals [B, dof] or [dof].

    joint=True builds one graph with B disjoint chains (one batched residual pass per
    linearisation for all of them; a single LM damping and stopping rule); joint=False loops over
    the trajectories (each stops on its own)."""
    cfg = (config or GPMPConfig.for_env(env)).validate()
    robot = env.robot
    init = np.asarray(init_positions, dtype=np.float64)
    if init.ndim == 2:
        init = init[None]
    B, n, dof = init.shape
    if dof != robot.dof:
        raise UserError(f"init_positions must have {robot.dof} columns for {env.name}, got {dof}")
    if n != cfg.n_support:
        cfg = replace(cfg, n_support=n)
    qs = np.broadcast_to(np.asarray(q_starts, dtype=np.float64), (B, dof))
    qg = np.broadcast_to(np.asarray(q_goals, dtype=np.float64), (B, dof))
    dt = cfg.time_step
    vel = _default_velocities(init, dt) if init_velocities is None else \
        np.broadcast_to(np.asarray(init_velocities, dtype=np.float64), init.shape)
    res_model = residuals or residuals_for(env, setting, cfg)

    if not joint and B > 1:
        t0 = time.perf_counter()
        parts = [optimize_many(env, setting, qs[b], qg[b], init[b:b + 1], cfg, vel[b:b + 1], True, res_model)
                 for b in range(B)]
        return GPMPResult(np.concatenate([p.positions for p in parts]),
                          np.concatenate([p.velocities for p in parts]),
                          np.concatenate([p.iterations for p in parts]),
                          np.concatenate([p.initial_error for p in parts]),
                          np.concatenate([p.final_error for p in parts]),
                          time.perf_counter() - t0, sum(p.linearizations for p in parts),
                          {"residual_seconds": sum(p.extra["residual_seconds"] for p in parts)})

    t0 = time.perf_counter()
    X0 = np.concatenate([init, vel], axis=-1)
    problem = _Problem(res_model, cfg, qs, qg, n)
    values = problem.values(X0)
    initial_error = problem.per_traj_error(values)
    values, iterations = problem.solve(values)
    final_error = problem.per_traj_error(values)
    X = problem.read(values)
    pos, v = X[..., :dof].copy(), X[..., dof:].copy()
    if cfg.snap_endpoints:
        pos[:, 0], pos[:, -1] = qs, qg
        v[:, 0] = v[:, -1] = 0.0
    seconds = time.perf_counter() - t0
    return GPMPResult(pos, v, np.full(B, iterations), initial_error, final_error, seconds,
                      problem.cache.refreshes, {"residual_seconds": problem.cache.seconds})


class _Problem:
    """The factor graph of B disjoint trajectory chains for one configuration."""

    def __init__(self, res_model: Residuals, cfg: GPMPConfig, qs: np.ndarray, qg: np.ndarray, n: int):
        import gtsam

        self.cfg, self.n = cfg, n
        B, dof = qs.shape
        self.B, self.dof = B, dof
        dt = cfg.time_step
        Phi, _, R = gp_prior_matrices(dt, cfg.sigma_gp**2, dof)
        A1, A2 = R @ Phi, -R
        prior_noise = gtsam.noiseModel.Isotropic.Sigma(2 * dof, cfg.sigma_start_goal)
        graph = gtsam.NonlinearFactorGraph()
        self.chains = [[_key(b, i, n) for i in range(n)] for b in range(B)]
        cache = _CollisionCache(res_model, [k for keys in self.chains for k in keys[1:-1]],
                                res_model.sigma_vector(cfg))
        self.owner = []  # factor index range per trajectory
        for b, keys in enumerate(self.chains):
            first = graph.size()
            graph.add(gtsam.PriorFactorVector(keys[0], np.concatenate([qs[b], np.zeros(dof)]), prior_noise))
            graph.add(gtsam.PriorFactorVector(keys[-1], np.concatenate([qg[b], np.zeros(dof)]), prior_noise))
            for i in range(n - 1):
                graph.add(_gp_factor_from(keys[i], keys[i + 1], A1, A2))
            for k in keys[1:-1]:
                graph.add(cache.factor(k))
            self.owner.append((first, graph.size()))
        self.graph, self.cache = graph, cache
        # constant part of diag(JᵀJ): GP factors and the start/goal priors; rows of the collision states
        d = np.zeros((B, n, 2 * dof))
        d[:, :-1] += (A1 * A1).sum(axis=0)
        d[:, 1:] += (A2 * A2).sum(axis=0)
        d[:, [0, -1]] += 1.0 / cfg.sigma_start_goal**2
        self.const_diag = d.reshape(B * n, 2 * dof)
        self.coll_rows = np.array([b * n + i for b in range(B) for i in range(1, n - 1)], dtype=np.int64)

    def values(self, X: np.ndarray):
        import gtsam

        values = gtsam.Values()
        for b, keys in enumerate(self.chains):
            for i, k in enumerate(keys):
                values.insert(k, X[b, i])
        return values

    def read(self, values) -> np.ndarray:
        return np.stack([values.atVector(k) for keys in self.chains for k in keys]).reshape(
            self.B, self.n, 2 * self.dof)

    def per_traj_error(self, values) -> np.ndarray:
        if self.B == 1:
            return np.array([self.graph.error(values)])
        g = self.graph
        return np.array([sum(g.at(j).error(values) for j in range(f0, f1)) for f0, f1 in self.owner])

    def hessian_diagonal(self) -> np.ndarray:
        """diag(JᵀJ) per state [B·n, 2dof] of the whitened system at the cache's linearisation
        point (the Marquardt damping of LM): constant GP and prior parts plus the collision rows."""
        d = self.const_diag.copy()
        wj = self.cache.jac / self.cache.sigmas[:, None]
        d[self.coll_rows] += (wj * wj).sum(axis=1)
        return d

    def solve(self, values):
        """Levenberg–Marquardt (Marquardt damping λ·diag(JᵀJ), λ ×/÷ 10 per rejected/accepted
        step, GTSAM's defaults and stopping rules) or Gauss–Newton, driven from Python.

        GTSAM's own optimizers call every CustomFactor with a *copy* of their internal Values (the
        Python binding cannot reference it), which costs O(n) per factor and O(n²) per iteration
        (≈0.25 ms per factor at n = 1024). Linearising and evaluating the graph at a Python-owned
        Values avoids the copy; GTSAM still does the linearisation, the sparse elimination and the
        retraction."""
        import gtsam

        cfg = self.cfg
        graph = self.graph
        lm = cfg.optimizer == "lm"
        err = graph.error(values)
        lam = cfg.lambda_initial
        keys = [k for keys in self.chains for k in keys]
        width = 2 * self.dof
        zeros = np.zeros(width)
        unit = gtsam.noiseModel.Unit.Create(width)
        iterations = 0
        self.solves = 0
        while iterations < cfg.max_iters:
            lin = graph.linearize(values)  # leaves the collision cache at `values`
            if lm:
                diag = np.clip(self.hessian_diagonal(), 1e-6, 1e32)
            iterations += 1
            while True:
                if lm:
                    damped = lin.clone()
                    sq = np.sqrt(lam * diag)
                    for k, row in zip(keys, sq, strict=True):
                        damped.add(k, np.diag(row), zeros, unit)
                    delta = damped.optimize()
                else:
                    delta = lin.optimize()
                self.solves += 1
                new = values.retract(delta)
                new_err = graph.error(new)
                if new_err <= err:
                    lam = lam / 10.0
                    break
                if not lm:
                    return values, iterations  # Gauss-Newton step increased the error: stop
                lam *= 10.0
                if lam > cfg.lambda_upper_bound:
                    return values, iterations  # no decrease at any damping: converged
            decrease = err - new_err
            values, err = new, new_err
            if decrease <= cfg.absolute_error_tol or decrease <= cfg.relative_error_tol * (err + decrease):
                break
        return values, iterations


def optimize(env: Environment, setting: str, q_start, q_goal, init_positions: np.ndarray,
             config: GPMPConfig | None = None, init_velocities=None) -> GPMPResult:
    """Optimise one trajectory from init_positions [n, dof] (velocities: central differences of
    the positions with zero endpoint velocity unless given). Returns positions/velocities [n, dof]."""
    init = np.asarray(init_positions, dtype=np.float64)
    if init.ndim != 2:
        raise UserError(f"init_positions must have shape [n, dof], got {list(init.shape)}")
    vel = None if init_velocities is None else np.asarray(init_velocities, dtype=np.float64)[None]
    r = optimize_many(env, setting, q_start, q_goal, init[None], config, vel, joint=True)
    return GPMPResult(r.positions[0], r.velocities[0], int(r.iterations[0]), float(r.initial_error[0]),
                      float(r.final_error[0]), r.seconds, r.linearizations, r.extra)


# ---- initialisations ----------------------------------------------------------------------------
def straight_line(q_start, q_goal, n_support: int) -> np.ndarray:
    tau = np.linspace(0.0, 1.0, n_support)[:, None]
    return (1 - tau) * np.asarray(q_start, dtype=np.float64) + tau * np.asarray(q_goal, dtype=np.float64)


def sample_prior_initialisations(q_start, q_goal, n_support: int, n_samples: int,
                                 config: GPMPConfig | None = None, rng: np.random.Generator | None = None,
                                 return_velocities: bool = False):
    """Samples from the GP prior around the straight line, as mp_baselines' GPMP2 initialisation
    (mpd-reference.md §8.1): x = μ + δ with μ the constant-velocity straight line from q_start to
    q_goal (velocity (q_g − q_s)/duration, zero at both endpoints) and δ ~ N(0, (AᵀKA)⁻¹), where
    AᵀKA is the precision of the start prior (σ_start_init), the constant-velocity GP factors
    (Q_c = σ_gp_init²·I, dt = config.time_step) and the goal prior (σ_goal_init). The precision is
    identical for every DOF, so one banded Cholesky factor of the [2n, 2n] per-DOF precision serves
    all DOFs and samples. Endpoint positions are then set exactly to q_start / q_goal and endpoint
    velocities to 0. Returns positions [n_samples, n, dof] (and velocities when asked)."""
    from scipy.linalg import cholesky_banded, solve_banded

    cfg = config or GPMPConfig()
    rng = rng if rng is not None else np.random.default_rng()
    qs, qg = np.asarray(q_start, dtype=np.float64), np.asarray(q_goal, dtype=np.float64)
    dof, n = len(qs), int(n_support)
    cfg = replace(cfg, n_support=n)
    dt = cfg.time_step
    Phi1, _, R1 = gp_prior_matrices(dt, cfg.sigma_gp_init**2, 1)  # per-DOF 2x2
    N = 2 * n
    u = 3  # upper bandwidth of the interleaved [p_0, v_0, p_1, v_1, ...] precision
    ab = np.zeros((u + 1, N))

    def add(i0, block):
        k = block.shape[0]
        for a in range(k):
            for c in range(a, k):
                ab[u + a - c, i0 + c] += block[a, c]

    add(0, np.eye(2) / cfg.sigma_start_init**2)
    add(N - 2, np.eye(2) / cfg.sigma_goal_init**2)
    A = np.hstack([R1 @ Phi1, -R1])  # rows of one GP factor over [x_i, x_{i+1}]
    G = A.T @ A
    for i in range(n - 1):
        add(2 * i, G)
    U = cholesky_banded(ab, lower=False)
    z = rng.standard_normal((N, n_samples * dof))
    delta = solve_banded((0, u), U, z).reshape(n, 2, n_samples, dof).transpose(2, 0, 1, 3)
    mean_p = straight_line(qs, qg, n)
    mean_v = np.broadcast_to((qg - qs) / cfg.duration, (n, dof)).copy()
    mean_v[0] = mean_v[-1] = 0.0
    pos = mean_p[None] + delta[:, :, 0]
    vel = mean_v[None] + delta[:, :, 1]
    pos[:, 0], pos[:, -1] = qs, qg
    vel[:, 0] = vel[:, -1] = 0.0
    return (pos, vel) if return_velocities else pos
