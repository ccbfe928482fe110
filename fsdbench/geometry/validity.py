"""The one validity checker: used by datasets, every planner's evaluation and every table.

A trajectory [N, dof] is read as the piecewise-linear path through its waypoints.

`exact` (default): valid iff every waypoint is inside the joint limits, and every configuration along
the path — sampled so that consecutive checked configurations are at most `robot.check_step` apart
(0.005 Euclidean for the point mass, 0.01 rad max-abs per joint for the Panda), waypoints included —
has (a) no collision sphere intersecting an obstacle (sphere radii honoured, plus `margin`, default 0),
(b) every sphere inside the workspace limits, (c) for the Panda, no self-collision (sphere pairs of
the reference's self-collision link pairs). The sampling depends only on the path, not on N, so one
geometric path gets the same verdict at every resolution.

`mpd`: the MPD reference semantics (environments.md §9.3-9.4) for comparison with published numbers:
5 points per segment at fractions 1/6..5/6 (waypoints excluded), each robot point treated as a point
with a 0.01 margin in place of the sphere radii, the reference's self-collision point model with
threshold 0.01, and the waypoint joint-limit check.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from fsdbench.env import Environment, check_setting
from fsdbench.errors import UserError

if TYPE_CHECKING:
    import torch

    from fsdbench.geometry.robots import Robot

REASONS = ("valid", "limits", "obstacle", "self", "workspace")
CHECKERS = ("exact", "mpd")
MPD_MARGIN = 0.01
MPD_POINTS_PER_SEGMENT = 5
JOINT_LIMIT_TOL = 1e-6  # tolerance for float32 round-off on limits
PANDA_CHUNK = 2048  # configurations per batch through FK and the collision tests


@dataclass
class CheckResult:
    valid: np.ndarray  # [B] bool
    reason: list[str]  # [B] one of REASONS (first failing test in that order)
    n_checked: np.ndarray  # [B] configurations checked
    n_colliding: np.ndarray  # [B] configurations in collision (obstacle/self/workspace)

    @property
    def valid_fraction(self) -> float:
        return float(self.valid.mean()) if len(self.valid) else 0.0

    def to_json(self) -> dict:
        return {"valid": [bool(v) for v in self.valid], "reason": list(self.reason)}


class ValidityChecker:
    """Batched validity of configurations and trajectories for one environment and setting."""

    def __init__(self, env: Environment, setting: str = "train", checker: str = "exact",
                 margin: float = 0.0, chunk: int | None = None):
        from fsdbench.runtime import torch_setup

        torch = torch_setup()
        check_setting(setting)
        if checker not in CHECKERS:
            raise UserError(f"unknown checker '{checker}'; valid: {', '.join(CHECKERS)}")
        self.env, self.setting, self.mode, self.margin = env, setting, checker, float(margin)
        self.robot = env.robot
        self.obstacles = env.obstacles(setting)
        self.dtype = torch.float32
        self.obst = self.obstacles.tensors(self.dtype)
        lo, hi = env.workspace_arrays()
        self.ws_lo = torch.as_tensor(lo, dtype=self.dtype)
        self.ws_hi = torch.as_tensor(hi, dtype=self.dtype)
        self.q_lo = torch.as_tensor(self.robot.q_lower, dtype=torch.float64)
        self.q_hi = torch.as_tensor(self.robot.q_upper, dtype=torch.float64)
        if checker == "mpd":
            radii = torch.full((len(self.robot.sphere_radii),), MPD_MARGIN, dtype=self.dtype)
        else:
            radii = torch.as_tensor(self.robot.sphere_radii, dtype=self.dtype) + self.margin
        self.radii = radii
        self.chunk = chunk or (65_536 if self.robot.dof <= 3 else PANDA_CHUNK)
        self._grid = None
        # segment_valid's numpy path: a robot whose configuration is the centre of its one disc
        self._point_robot = self.robot.workspace_dim == self.robot.dof and len(self.robot.sphere_radii) == 1
        if self._point_robot:
            self._obst32 = {k: v.astype(np.float32) for k, v in self.obstacles.arrays().items()}
            self._radius32 = self.radii.numpy()[0]
            self._ws32 = (self.ws_lo.numpy(), self.ws_hi.numpy())

    @property
    def grid(self):
        """Tabulated-SDF accelerator (built lazily; the verdict stays exact, see DistanceGrid)."""
        if self._grid is None:
            from fsdbench.geometry.primitives import DistanceGrid

            lo, hi = self.env.workspace_arrays()
            pad = 0.1
            cell = 0.005 if self.robot.workspace_dim == 2 else 0.02
            self._grid = DistanceGrid(self.obstacles, lo - pad, hi + pad, cell, self.dtype)
        return self._grid

    # ---- configurations -------------------------------------------------------------------------
    def config_flags(self, q):
        """Per-configuration collision flags (obstacle, self, workspace) for q [M, dof] (torch)."""
        import torch

        q = q.to(self.dtype)
        obstacle, selfc, workspace = [], [], []
        with torch.no_grad():
            for start in range(0, q.shape[0], self.chunk):
                qc = q[start:start + self.chunk]
                c = self.robot.spheres(qc)  # [m, S, D]
                obstacle.append(self.grid.collides(c, self.radii).any(dim=-1))
                workspace.append(((c - self.radii[:, None] < self.ws_lo) |
                                  (c + self.radii[:, None] > self.ws_hi)).any(dim=-1).any(dim=-1))
                if self.mode == "mpd":
                    sdist = self.robot.mpd_self_distance(qc)
                    selfc.append((sdist < MPD_MARGIN).any(dim=-1) if sdist is not None
                                 else torch.zeros(len(qc), dtype=torch.bool))
                else:
                    selfc.append(self.robot.self_collision(qc, centers=c))
        return torch.cat(obstacle), torch.cat(selfc), torch.cat(workspace)

    def within_limits(self, q):
        q = q.to(self.q_lo.dtype)
        return ((q >= self.q_lo - JOINT_LIMIT_TOL) & (q <= self.q_hi + JOINT_LIMIT_TOL)).all(dim=-1)

    def configs_valid(self, q) -> np.ndarray:
        """Validity of single configurations [M, dof] (limits, obstacles, self, workspace)."""
        import torch

        q = torch.as_tensor(np.asarray(q), dtype=torch.float64).reshape(-1, self.robot.dof)
        ob, se, ws = self.config_flags(q)
        return (self.within_limits(q) & ~ob & ~se & ~ws).numpy()

    # ---- trajectories ---------------------------------------------------------------------------
    def densify(self, trajs):
        """Configurations along the piecewise-linear paths: (points [M, dof], trajectory index [M])."""
        import torch

        B, N, dof = trajs.shape
        q0 = trajs[:, :-1].reshape(-1, dof)
        dq = (trajs[:, 1:] - trajs[:, :-1]).reshape(-1, dof)
        seg_traj = torch.arange(B).repeat_interleave(N - 1)
        if self.mode == "mpd":
            fr = torch.arange(1, MPD_POINTS_PER_SEGMENT + 1, dtype=trajs.dtype) / (MPD_POINTS_PER_SEGMENT + 1)
            pts = (q0[:, None, :] + fr[None, :, None] * dq[:, None, :]).reshape(-1, dof)
            return pts, seg_traj.repeat_interleave(MPD_POINTS_PER_SEGMENT)
        n = torch.ceil(self.robot.step_distance(dq) / self.robot.check_step).clamp(min=1).long()
        seg = torch.arange(len(n)).repeat_interleave(n)
        offsets = torch.cumsum(n, 0) - n
        frac = (torch.arange(int(n.sum())) - offsets[seg]).to(trajs.dtype) / n[seg].to(trajs.dtype)
        pts = q0[seg] + frac[:, None] * dq[seg]
        # the final waypoint of every trajectory closes the path
        pts = torch.cat([pts, trajs[:, -1]], dim=0)
        idx = torch.cat([seg_traj[seg], torch.arange(B)])
        return pts, idx

    def segment_valid(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Validity of the straight segment a → b: `check` on the 2-waypoint path, the same verdict.

        OMPL asks for one edge at a time (tens of thousands per RRT run), where the batched torch
        path costs ~1 ms a call in fixed overhead. For a point robot (configuration = the centre of
        its one disc) the same steps run here in numpy: limits at the two waypoints, the points at
        `check_step`, the analytic float32 signed distance (what the grid accelerator reproduces
        exactly) and the workspace faces. Other robots go through `check`. Tested against `check`."""
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        if not self._point_robot or self.mode != "exact":
            return bool(self.check(np.stack([a, b])[None]).valid[0])
        ends = np.stack([a, b])
        if not ((ends >= self.robot.q_lower - JOINT_LIMIT_TOL) & (ends <= self.robot.q_upper + JOINT_LIMIT_TOL)).all():
            return False
        dq = b - a
        n = max(1, int(np.ceil(np.sqrt((dq * dq).sum()) / self.robot.check_step)))
        pts = np.concatenate([a + (np.arange(n, dtype=np.float64) / n)[:, None] * dq, b[None]]).astype(np.float32)
        r = self._radius32
        if ((pts - r < self._ws32[0]) | (pts + r > self._ws32[1])).any():
            return False
        o = self._obst32
        if len(o["sphere_r"]):
            d = np.sqrt(((pts[:, None, :] - o["sphere_c"]) ** 2).sum(-1)) - o["sphere_r"]
            if (d < r).any():
                return False
        if len(o["box_h"]):
            q = np.abs(pts[:, None, :] - o["box_c"]) - o["box_h"]
            d = np.sqrt((np.maximum(q, 0) ** 2).sum(-1)) + np.minimum(q.max(-1), 0)
            if (d < r).any():
                return False
        return True

    def check(self, trajs) -> CheckResult:
        """Validity of trajectories [B, N, dof] or [N, dof] (numpy or torch)."""
        import torch

        trajs = self._as_trajs(trajs)
        B = trajs.shape[0]
        limits_ok = self.within_limits(trajs).all(dim=-1)
        ob_n = torch.zeros(B, dtype=torch.long)
        se_n = torch.zeros(B, dtype=torch.long)
        ws_n = torch.zeros(B, dtype=torch.long)
        tot = torch.zeros(B, dtype=torch.long)
        coll_n = torch.zeros(B, dtype=torch.long)
        # Densify per block of trajectories so that memory stays bounded at any N.
        block = max(1, min(B, 4096 if self.robot.dof <= 3 else 256))
        for b0 in range(0, B, block):
            pts, idx = self.densify(trajs[b0:b0 + block])
            idx = idx + b0
            ob, se, ws = self.config_flags(pts)
            ob_n.index_add_(0, idx, ob.long())
            se_n.index_add_(0, idx, se.long())
            ws_n.index_add_(0, idx, ws.long())
            coll_n.index_add_(0, idx, (ob | se | ws).long())
            tot.index_add_(0, idx, torch.ones_like(idx))
        reason = []
        for i in range(B):
            if not limits_ok[i]:
                reason.append("limits")
            elif ob_n[i] > 0:
                reason.append("obstacle")
            elif se_n[i] > 0:
                reason.append("self")
            elif ws_n[i] > 0:
                reason.append("workspace")
            else:
                reason.append("valid")
        valid = np.array([r == "valid" for r in reason], dtype=bool)
        return CheckResult(valid, reason, tot.numpy(), coll_n.numpy())

    def _as_trajs(self, trajs):
        import torch

        t = torch.as_tensor(np.asarray(trajs) if not isinstance(trajs, torch.Tensor) else trajs)
        if t.ndim == 2:
            t = t[None]
        if t.ndim != 3 or t.shape[-1] != self.robot.dof:
            raise UserError(f"trajectories must have shape [B, N, {self.robot.dof}] or [N, {self.robot.dof}] "
                            f"for {self.env.name}, got {list(t.shape)}")
        if t.shape[1] < 2:
            raise UserError(f"a trajectory needs at least 2 waypoints, got {t.shape[1]}")
        if not torch.isfinite(t).all():
            raise UserError("trajectories contain NaN or infinite values")
        return t.to(torch.float64)


def collision_cost(env: Environment, setting: str, q, margin: float = 0.0, obstacles_only=None):
    """Differentiable collision cost per configuration q [..., dof] (torch): the sum over collision
    spheres of relu(radius + margin - sdf), plus the same hinge on the workspace faces and, for the
    Panda, on the self-clearance. Zero exactly when the configuration is clear by `margin`."""
    import torch

    robot = env.robot
    obst = (obstacles_only or env.obstacles(setting)).tensors(q.dtype)
    from fsdbench.geometry.primitives import signed_distance

    c = robot.spheres(q)
    r = torch.as_tensor(robot.sphere_radii, dtype=q.dtype) + margin
    cost = torch.relu(r - signed_distance(c, obst)).sum(dim=-1)
    lo, hi = (torch.as_tensor(a, dtype=q.dtype) for a in env.workspace_arrays())
    cost = cost + (torch.relu(lo - (c - r[:, None])) + torch.relu((c + r[:, None]) - hi)).sum(dim=(-1, -2))
    sd = robot.self_collision_distance(q, centers=c) if robot.dof > 3 else None
    if sd is not None:
        cost = cost + torch.relu(margin - sd).sum(dim=-1)
    return cost


def joint_limit_excess(robot: Robot, q: torch.Tensor, eps: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """How far each coordinate of q [..., dof] (torch) lies below q_lower + eps and above q_upper − eps:
    two non-negative tensors shaped like q, zero inside the shrunk limits (each guidance cost applies
    its own norm to them)."""
    import torch

    lo = (torch.as_tensor(robot.q_lower, dtype=torch.float32) + eps).to(q.dtype)
    hi = (torch.as_tensor(robot.q_upper, dtype=torch.float32) - eps).to(q.dtype)
    return torch.relu(lo - q), torch.relu(q - hi)
