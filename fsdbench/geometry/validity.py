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
from fsdbench.geometry.primitives import clearance

if TYPE_CHECKING:
    import torch

    from fsdbench.geometry.robots import Robot

REASONS = ("valid", "limits", "obstacle", "self", "workspace")
CHECKERS = ("exact", "mpd")
MPD_MARGIN = 0.01
MPD_POINTS_PER_SEGMENT = 5
JOINT_LIMIT_TOL = 1e-6  # tolerance for float32 round-off on limits
PANDA_CHUNK = 8192  # configurations per batch through FK and the collision tests (decisions: checker-chunks)
POINT_CHUNK = 65_536
BLOCK_CONFIGS = 2_000_000  # densified configurations per block of trajectories in `check`
ONE_PASS_CONFIGS = 2048  # up to this many configurations per block, `check` tests them in one pass
GRID_MIN_CONFIGS = 4096  # smaller batches use the analytic distance: no grid to build (start-up)
# float32 clearances within this distance (m) of zero are settled again in float64; float32 FK and
# distances err by < 1e-6 m (tests/test_validity.py), so no verdict outside the band can change.
FLOAT32_BAND = 1e-4
GRID_CELL_3D = 0.03  # m; 0.015-0.04 within 10 % of each other (decisions: checker-chunks)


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
    """Batched validity of configurations and trajectories for one environment and setting.

    Per configuration the verdict is that of float64 geometry: the tests run in float32 and every
    configuration whose obstacle, workspace or self clearance lies within FLOAT32_BAND of zero is
    settled again in float64 (docs/decisions.md: checker-float32-band). A trajectory stops being
    checked once one of its configurations fails (`check`, `exhaustive=False`)."""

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
        lo, hi = env.workspace_arrays()
        self.q_lo = torch.as_tensor(self.robot.q_lower, dtype=torch.float64)
        self.q_hi = torch.as_tensor(self.robot.q_upper, dtype=torch.float64)
        if checker == "mpd":
            radii = torch.full((len(self.robot.sphere_radii),), MPD_MARGIN, dtype=torch.float64)
        else:
            radii = torch.as_tensor(self.robot.sphere_radii, dtype=torch.float64) + self.margin
        # the constants of both precisions, built once
        self._geometry = {dt: {"obst": self.obstacles.tensors(dt), "radii": radii.to(dt),
                               "ws_lo": torch.as_tensor(lo, dtype=dt), "ws_hi": torch.as_tensor(hi, dtype=dt)}
                          for dt in (torch.float32, torch.float64)}
        self.radii = radii.to(self.dtype)
        self.chunk = chunk or (POINT_CHUNK if self.robot.dof <= 3 else PANDA_CHUNK)
        self._grid = None
        self._self_band = None
        if self.robot.dof > 3 and checker == "exact":
            # self_margin = (d² − rs²)/(2 rs) = (d − rs)(d + rs)/(2 rs): |d − rs| < band ⇒ |margin| below this
            rs_min = float(self.robot.self_pair_radii.min())
            self._self_band = FLOAT32_BAND * (1 + FLOAT32_BAND / (2 * rs_min))
        # segment_valid's numpy path: a robot whose configuration is the centre of its one disc
        self._point_robot = self.robot.workspace_dim == self.robot.dof and len(self.robot.sphere_radii) == 1
        if self._point_robot:
            self._obst64 = self.obstacles.arrays()
            self._radius64 = float(radii[0])
            self._ws64 = (np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64))

    @property
    def grid(self):
        """Tabulated-SDF accelerator (built lazily; the verdict stays exact, see DistanceGrid)."""
        if self._grid is None:
            from fsdbench.geometry.primitives import DistanceGrid
            from fsdbench.runtime import workdir

            # the workspace and every place the robot's spheres can reach: configurations whose
            # spheres leave the grid take the analytic path for all their spheres
            lo, hi = self.env.workspace_arrays()
            reach_lo, reach_hi = self.robot.reach_box()
            pad = 0.1
            lo, hi = np.minimum(lo, reach_lo) - pad, np.maximum(hi, reach_hi) + pad
            cell = 0.005 if self.robot.workspace_dim == 2 else GRID_CELL_3D
            self._grid = DistanceGrid(self.obstacles, lo, hi, cell, self.dtype, cache_dir=workdir() / "cache")
        return self._grid

    # ---- configurations -------------------------------------------------------------------------
    def _centres(self, q):
        """Sphere centres [m, 3, S] (coordinate-major) of configurations q [m, dof]."""
        if self._point_robot:
            return q[:, :, None]
        return self.robot.kinematics.centres_by_axis(q)

    def _obstacle_margin(self, c, band: float, lowest=None, highest=None):
        """Per configuration, min over spheres of sdf(centre) − r, exact wherever it is below `band`
        (elsewhere only known to be ≥ band, or, for a certain hit, ≤ −band)."""
        import torch

        geo = self._geometry[c.dtype]
        r = geo["radii"]
        pts = c.transpose(1, 2)  # [m, S, D] view
        if band <= 0 or (self._grid is None and len(c) < GRID_MIN_CONFIGS):
            return torch.cat([(clearance(pts[i:i + 2048], geo["obst"]) - r).amin(dim=-1)
                              for i in range(0, len(pts), 2048)]) if len(pts) else pts.new_zeros(0)
        g = self.grid
        upper, lower = g.bounds(c, g.covers(lowest, highest))  # [m, S]: sdf within [lower, upper]
        upper, lower = upper - r, lower - r
        margin = upper.amin(dim=-1)  # ≥ the true margin: certain hits end below −band
        unsure = (lower < band) & (margin[:, None] >= -band)
        if unsure.any():
            sel = unsure.nonzero(as_tuple=True)
            exact = torch.full_like(margin, float("inf")).scatter_reduce_(
                0, sel[0], clearance(pts[sel], g.obst) - r[sel[1]], "amin")
            margin = torch.where(unsure.any(dim=-1), exact, margin)
        return margin

    def _flags(self, q, band: float, all_classes: bool = True):
        """(obstacle, self, workspace, borderline) bool [m] for q [m, dof] in q's dtype; `band` > 0
        marks the configurations whose verdict float32 round-off could change. `all_classes=False`
        skips the self test where an obstacle already collides (self is then reported False)."""
        import torch

        geo = self._geometry[q.dtype]
        r = geo["radii"]
        c = self._centres(q)  # [m, 3, S]
        lowest, highest = (c - r).amin(dim=2), (c + r).amax(dim=2)  # [m, D]
        ob_m = self._obstacle_margin(c, band, lowest, highest)
        ws_m = torch.minimum((lowest - geo["ws_lo"]).amin(dim=1), (geo["ws_hi"] - highest).amin(dim=1))
        obstacle, workspace = ob_m < 0, ws_m < 0
        borderline = (ob_m.abs() < band) | (ws_m.abs() < band)
        if self.mode == "mpd":
            sdist = self.robot.mpd_self_distance(q)
            selfc = ((sdist < MPD_MARGIN).any(dim=-1) if sdist is not None
                     else torch.zeros(len(q), dtype=torch.bool))
        elif self._self_band is not None:
            # configurations certainly clear beyond the band need no pairs; the rest get all 201
            se_m = torch.full((len(q),), float("inf"), dtype=q.dtype)
            # all_classes=False: only where no obstacle collides (the culling test included)
            todo = torch.arange(len(q)) if all_classes else (~obstacle).nonzero(as_tuple=True)[0]
            ct = c if all_classes else c[todo]
            if band > 0 and len(todo):
                near = ~self.robot.self_far(ct, self._self_band)
                todo, ct = todo[near], ct[near]
            if len(todo):
                se_m[todo] = self.robot.self_margin(ct, q.dtype)
            selfc = se_m < 0
            borderline |= se_m.abs() < self._self_band
        else:
            selfc = torch.zeros(len(q), dtype=torch.bool)
        return obstacle, selfc, workspace, borderline & (band > 0)

    def config_flags(self, q, all_classes: bool = True):
        """Per-configuration collision flags (obstacle, self, workspace) for q [M, dof] (torch).
        `all_classes=False`: the self flag only where no obstacle collides (enough for a verdict and
        for `check`'s first failure class, 20-40 % faster on colliding batches)."""
        import torch

        q64 = q.to(torch.float64)
        q32 = q64.to(self.dtype)
        if not len(q):
            empty = torch.zeros(0, dtype=torch.bool)
            return empty, empty, empty
        with torch.no_grad():
            parts = [self._flags(q32[start:start + self.chunk], FLOAT32_BAND, all_classes)
                     for start in range(0, q.shape[0], self.chunk)]
            ob, se, ws, border = (torch.cat(p) for p in zip(*parts, strict=True))
            if border.any():  # settle the configurations near a boundary in float64, in one pass
                sel = border.nonzero(as_tuple=True)[0]
                ob[sel], se[sel], ws[sel], _ = self._flags(q64[sel], 0.0, all_classes)
        return ob, se, ws

    def within_limits(self, q):
        q = q.to(self.q_lo.dtype)
        return ((q >= self.q_lo - JOINT_LIMIT_TOL) & (q <= self.q_hi + JOINT_LIMIT_TOL)).all(dim=-1)

    def configs_valid(self, q) -> np.ndarray:
        """Validity of single configurations [M, dof] (limits, obstacles, self, workspace)."""
        import torch

        q = torch.as_tensor(np.asarray(q), dtype=torch.float64).reshape(-1, self.robot.dof)
        ob, se, ws = self.config_flags(q, all_classes=False)
        return (self.within_limits(q) & ~ob & ~se & ~ws).cpu().numpy()

    # ---- trajectories ---------------------------------------------------------------------------
    def densify(self, trajs):
        """Every configuration `check` may test, in path order: (points [M, dof], trajectory index [M]).
        The brute-force enumeration (the 'mpd' mode checks exactly these; tests compare with it)."""
        import torch

        B, N, dof = trajs.shape
        q0 = trajs[:, :-1].reshape(-1, dof)
        dq = (trajs[:, 1:] - trajs[:, :-1]).reshape(-1, dof)
        seg_traj = torch.arange(B).repeat_interleave(N - 1)
        if self.mode == "mpd":
            fr = torch.arange(1, MPD_POINTS_PER_SEGMENT + 1, dtype=trajs.dtype) / (MPD_POINTS_PER_SEGMENT + 1)
            pts = (q0[:, None, :] + fr[None, :, None] * dq[:, None, :]).reshape(-1, dof)
            return pts, seg_traj.repeat_interleave(MPD_POINTS_PER_SEGMENT)
        n = self._substeps(dq)
        seg = torch.arange(len(n)).repeat_interleave(n)
        offsets = torch.cumsum(n, 0) - n
        k = torch.arange(int(n.sum())) - offsets[seg]
        pts = _interpolate(q0, dq, n, seg, k)
        # the final waypoint of every trajectory closes the path
        pts = torch.cat([pts, trajs[:, -1]], dim=0)
        idx = torch.cat([seg_traj[seg], torch.arange(B)])
        return pts, idx

    def _substeps(self, dq):
        """Sub-steps n ≥ 1 per segment: configurations k/n, k = 0..n−1, at most check_step apart."""
        import torch

        return torch.ceil(self.robot.step_distance(dq) / self.robot.check_step).clamp(min=1).long()

    def _levels(self, trajs):
        """The configurations of `densify`, coarse to fine: yields (points, trajectory index) for the
        waypoints (the two endpoints, then the interior waypoints that are odd multiples of 2^L, L
        falling to 0: a long trajectory that fails is dropped after a few of its waypoints), then per
        segment the sub-steps k that are odd multiples of s = 2^L, L falling to 0."""
        import torch

        B, N, dof = trajs.shape
        q0 = trajs[:, :-1].reshape(-1, dof)
        dq = (trajs[:, 1:] - trajs[:, :-1]).reshape(-1, dof)
        seg_traj = torch.arange(B).repeat_interleave(N - 1)
        i = torch.arange(N)
        powers = 2 ** torch.arange(N.bit_length() + 1)
        level = torch.searchsorted(powers, i & -i)  # i is an odd multiple of 2^level (integer-exact)
        level[0] = level[-1] = N.bit_length() + 1  # the endpoints first
        for lv in torch.unique(level).flip(0):
            pick = i[level == lv]
            yield trajs[:, pick].reshape(-1, dof), torch.arange(B).repeat_interleave(len(pick))
        n = self._substeps(dq)
        top = int(n.max()) - 1 if len(n) else 0
        s = 1 << (top.bit_length() - 1) if top > 0 else 0
        while s >= 1:
            count = ((n - 1) // s + 1) // 2  # odd multiples of s below n
            seg = torch.arange(len(n)).repeat_interleave(count)
            if len(seg):
                first = torch.cumsum(count, 0) - count
                k = s * (2 * (torch.arange(len(seg)) - first[seg]) + 1)
                yield _interpolate(q0, dq, n, seg, k), seg_traj[seg]
            s //= 2

    def check(self, trajs, exhaustive: bool = False) -> CheckResult:
        """Validity of trajectories [B, N, dof] or [N, dof] (numpy or torch).

        The verdict is the same in both modes. By default a trajectory is checked coarse to fine
        (waypoints, then each segment by bisection) and dropped at its first failing level, and one
        outside the joint limits is not checked geometrically: `reason` is then the first failure class
        (in REASONS order) among the configurations checked, `n_checked` / `n_colliding` count those.
        `exhaustive=True` checks every configuration of every trajectory, so that `n_colliding`
        counts all colliding ones (the evaluation's collision intensity)."""
        import torch

        trajs = self._as_trajs(trajs)
        B = trajs.shape[0]
        limits_ok = self.within_limits(trajs).all(dim=-1)
        counts = torch.zeros(4, B, dtype=torch.long)  # obstacle, self, workspace, colliding
        tot = torch.zeros(B, dtype=torch.long)
        early = not exhaustive and self.mode == "exact"
        per = self._configs_per_trajectory(trajs)
        for block in self._blocks(per, limits_ok if early else None):
            alive = torch.ones(len(block), dtype=torch.bool)
            # coarse to fine pays off from a few thousand configurations; below, one pass costs less
            # than the extra calls (an OMPL edge check is a 2-waypoint call)
            levels = (self._levels(trajs[block]) if self.mode == "exact" and int(per[block].sum()) > ONE_PASS_CONFIGS
                      else [self.densify(trajs[block])])
            for pts, idx in levels:
                if early:
                    if not alive.any():
                        break
                    keep = alive[idx]
                    pts, idx = pts[keep], idx[keep]
                ob, se, ws = self.config_flags(pts, all_classes=False)
                coll = ob | se | ws
                gidx = block[idx]
                for row, flag in enumerate((ob, se, ws, coll)):
                    counts[row].index_add_(0, gidx, flag.long())
                tot.index_add_(0, gidx, torch.ones_like(gidx))
                if early:
                    alive[idx[coll]] = False
        reason = []
        for i in range(B):
            if not limits_ok[i]:
                reason.append("limits")
            elif counts[0, i] > 0:
                reason.append("obstacle")
            elif counts[1, i] > 0:
                reason.append("self")
            elif counts[2, i] > 0:
                reason.append("workspace")
            else:
                reason.append("valid")
        valid = np.array([r == "valid" for r in reason], dtype=bool)
        return CheckResult(valid, reason, tot.cpu().numpy(), counts[3].cpu().numpy())

    def _configs_per_trajectory(self, trajs):
        """The number of configurations `densify` enumerates per trajectory [B]."""
        import torch

        if self.mode == "mpd":
            return torch.full((trajs.shape[0],), MPD_POINTS_PER_SEGMENT * (trajs.shape[1] - 1))
        n = self._substeps((trajs[:, 1:] - trajs[:, :-1]).reshape(-1, trajs.shape[-1]))
        return n.reshape(trajs.shape[0], -1).sum(dim=1) + 1

    def _blocks(self, per, checked=None):
        """Trajectory indices in blocks of at most BLOCK_CONFIGS densified configurations (`per` [B]
        each; memory stays bounded at any N); `checked`: only these trajectories."""
        import torch

        ids = torch.arange(len(per)) if checked is None else checked.nonzero(as_tuple=True)[0]
        if not len(ids):
            return
        start, acc = 0, 0
        for i, c in enumerate(per[ids].tolist()):
            if acc and acc + c > BLOCK_CONFIGS:
                yield ids[start:i]
                start, acc = i, 0
            acc += c
        yield ids[start:]

    def segment_valid(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Validity of the straight segment a → b: `check` on the 2-waypoint path, the same verdict.

        OMPL asks for one edge at a time (tens of thousands per RRT run), where the batched torch
        path costs ~1 ms a call in fixed overhead. For a point robot (configuration = the centre of
        its one disc) the same steps run here in float64 numpy: limits at the two waypoints, the points
        at `check_step`, the analytic signed distance and the workspace faces. Other robots go through
        `check`. Tested against `check`."""
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        if not self._point_robot or self.mode != "exact":
            return bool(self.check(np.stack([a, b])[None]).valid[0])
        ends = np.stack([a, b])
        if not ((ends >= self.robot.q_lower - JOINT_LIMIT_TOL) & (ends <= self.robot.q_upper + JOINT_LIMIT_TOL)).all():
            return False
        dq = b - a
        n = max(1, int(np.ceil(np.sqrt((dq * dq).sum()) / self.robot.check_step)))
        pts = np.concatenate([a + (np.arange(n, dtype=np.float64) / n)[:, None] * dq, b[None]])
        r = self._radius64
        if ((pts - r < self._ws64[0]) | (pts + r > self._ws64[1])).any():
            return False
        o = self._obst64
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


def _interpolate(q0, dq, n, seg, k):
    """Configurations q0 + (k / n) · dq of segments `seg` (float64; `densify` and `_levels` share it,
    so both enumerate bit-identical configurations)."""
    frac = k.to(q0.dtype) / n[seg].to(q0.dtype)
    return q0[seg] + frac[:, None] * dq[seg]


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
