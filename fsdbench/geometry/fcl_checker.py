"""A second, independent per-configuration collision test built on python-fcl.

`FCLChecker` mirrors `ValidityChecker.config_flags` ('exact' mode): the same collision spheres (centres
from `robot.spheres`, which is shared; the Panda's in float64 on an instance of its own), but the
geometric tests are FCL's instead of the torch SDF:

- obstacles: robot spheres (radius + margin) against the environment's spheres/boxes, through two
  `DynamicAABBTreeCollisionManager`s (robot vs obstacles);
- 2D environments are embedded in 3D at z = 0: discs become spheres, boxes get a z extent (below);
- workspace: every sphere inside the workspace limits (numpy, centre ± radius, as the checker);
- self-collision (Panda): the sphere pairs of `Panda.self_collision` (`Panda._self_groups`: the hand,
  link6 and link5 spheres against the link2 spheres and the base column; the link4 spheres against the
  base column), sphere radii without the margin, as FCL sphere-sphere collisions between managers.

It is the state validity checker for the OMPL planners (`is_valid`), and a cross-check of the batched
torch checker in the tests.

Semantics. A sphere collides with an obstacle iff sdf(centre) < radius + margin: touching is not a
collision. FCL reports a contact when the distance is <= the radius, so every FCL sphere is shrunk by a
relative 2^-50 (~1e-15, a few ulps): an exact touch then reads as free, as in the torch checker, and the
remaining band of disagreement (~1e-16 m) is far below floating-point noise.

Measured cost (2 CPU cores shared with other work, load average ~3.6, torch 2.13 with 1 thread,
python-fcl 0.7; best of 5 runs over random configurations):
- `is_valid`, one configuration: point mass 8-12 µs (simple2d, dense2d; no torch on this path).
  Panda 400-750 µs (spheres3d, warehouse): the single-configuration FK (`robot.spheres`, i.e.
  pytorch-kinematics) takes 300-500 µs of it, the FCL tests (workspace, obstacles, self) 50-70 µs.
- `config_flags`, batched: point mass 4-6 µs per configuration; Panda 65-75 µs per configuration
  (batched float64 FK ~10 µs, the FCL loop the rest).
"""

from __future__ import annotations

import math
from functools import cache

import fcl
import numpy as np

from fsdbench.env import Environment, check_setting
from fsdbench.errors import UserError
from fsdbench.geometry.robots import Panda, PointMass

# 2D boxes become 3D boxes with this z extent, centred at z = 0. Any extent larger than twice the
# largest robot radius (0.01 + margin) gives the same verdict: a sphere at z = 0 can then only meet
# the box through its side faces, i.e. the 3D distance equals the 2D distance outside the box.
BOX_Z_EXTENT_2D = 1.0
JOINT_LIMIT_TOL = 1e-6  # the tolerance of ValidityChecker.within_limits
_SHRINK = 1.0 - 2.0 ** -50  # turns FCL's "distance <= r" into "distance < r" (see module docstring)


@cache
def _panda64():
    from fsdbench.runtime import torch_setup

    return Panda(dtype=torch_setup().float64)


def _first_hit(o1, o2, cdata):
    """Broadphase callback: stop at the first colliding pair."""
    if not cdata.done and fcl.collide(o1, o2, cdata.request, cdata.result):
        cdata.done = True
    return cdata.done


def _manager(objs):
    m = fcl.DynamicAABBTreeCollisionManager()
    if objs:
        m.registerObjects(objs)
    m.setup()
    return m


def _spheres(radii):
    return [fcl.CollisionObject(fcl.Sphere(float(r) * _SHRINK), fcl.Transform()) for r in radii]


class FCLChecker:
    """Per-configuration collision flags (obstacle, self, workspace) computed with python-fcl."""

    def __init__(self, env: Environment, setting: str = "train", margin: float = 0.0):
        check_setting(setting)
        self.env, self.setting, self.margin = env, setting, float(margin)
        self.robot = env.robot
        self.dim = self.robot.workspace_dim
        self.radii = np.asarray(self.robot.sphere_radii, dtype=np.float64) + self.margin
        if np.any(self.radii <= 0):
            raise UserError(f"margin {margin} leaves a non-positive collision radius")
        lo, hi = env.workspace_arrays()
        self.ws_lo, self.ws_hi = lo, hi
        self.q_lo = np.asarray(self.robot.q_lower, dtype=np.float64) - JOINT_LIMIT_TOL
        self.q_hi = np.asarray(self.robot.q_upper, dtype=np.float64) + JOINT_LIMIT_TOL
        self._q_lo_list, self._q_hi_list = self.q_lo.tolist(), self.q_hi.tolist()
        self._ws_lo_list, self._ws_hi_list = lo.tolist(), hi.tolist()
        # FK in float64 on a robot instance of our own, so the shared env.robot (float32 in the torch
        # checker) never switches dtype: Panda._chain_for converts its cached chain in place.
        self._fk_robot = _panda64() if isinstance(self.robot, Panda) else self.robot

        # Obstacles (static).
        obstacles = env.obstacles(setting)
        objs = []
        for s in obstacles.spheres:
            objs.append(fcl.CollisionObject(fcl.Sphere(float(s.radius)), fcl.Transform(self._pad(s.center))))
        for b in obstacles.boxes:
            size = tuple(b.size) + ((BOX_Z_EXTENT_2D,) if self.dim == 2 else ())
            objs.append(fcl.CollisionObject(fcl.Box(*map(float, size)), fcl.Transform(self._pad(b.center))))
        self._obst_objs = objs
        self._obst = _manager(objs)

        # Robot spheres (obstacle test, radius + margin).
        self._robot_objs = _spheres(self.radii)
        self._robot = _manager(self._robot_objs)
        # A single-sphere robot whose sphere is its configuration (the point mass): fast paths.
        self._single = self._robot_objs[0] if isinstance(self.robot, PointMass) else None
        self._single_r = float(self.radii[0])

        # Self-collision sphere groups (radii without the margin, as Panda.self_collision). With no
        # margin the obstacle-test objects are reused (an object may sit in several managers);
        # otherwise the self test has sphere objects of its own, placed separately.
        self._self = None
        groups = getattr(self.robot, "_self_groups", None) if self.robot.dof > 3 else None
        if groups is not None:
            upper, link2, link4, base_c, base_r, radii = (g.cpu().numpy() for g in groups)
            used = np.unique(np.concatenate([upper, link2, link4]))
            own = None if self.margin == 0.0 else _spheres(radii[used])
            obj = dict(zip(used.tolist(), own or [self._robot_objs[i] for i in used], strict=True))
            base_o = [fcl.CollisionObject(fcl.Sphere(float(r) * _SHRINK), fcl.Transform(np.asarray(c, float)))
                      for c, r in zip(base_c, base_r, strict=True)]
            link2_o = [obj[i] for i in link2.tolist()]
            self._self = {
                "own": own, "own_idx": used,
                "upper": _manager([obj[i] for i in upper.tolist()]),
                "link4": _manager([obj[i] for i in link4.tolist()]),
                "link2": link2_o,
                "lower": _manager(link2_o + base_o),  # link2 spheres and the base column
                "base": _manager(list(base_o)),
                "keep": (obj, base_o),  # the managers hold raw pointers: keep the objects alive
            }

    # ---- helpers ---------------------------------------------------------------------------------
    def _pad(self, c) -> np.ndarray:
        c = np.asarray(c, dtype=np.float64)
        return np.concatenate([c, np.zeros(3 - len(c))]) if len(c) < 3 else c

    def centers(self, q: np.ndarray) -> np.ndarray:
        """Sphere centres [M, S, 3] (float64; 2D robots padded with z = 0) from `robot.spheres`."""
        import torch

        with torch.inference_mode():
            c = self._fk_robot.spheres(torch.as_tensor(q, dtype=torch.float64)).cpu().numpy()
        if self.dim == 2:
            c = np.concatenate([c, np.zeros((*c.shape[:-1], 1))], axis=-1)
        return c

    @staticmethod
    def _collide(manager, other) -> bool:
        cdata = fcl.CollisionData()
        manager.collide(other, cdata, _first_hit)
        return cdata.result.is_collision

    def _workspace(self, c: np.ndarray) -> np.ndarray:
        """Bool [...]: some sphere leaves the workspace (c [..., S, 3])."""
        r = self.radii[:, None]
        d = self.dim
        return ((c[..., :d] - r < self.ws_lo) | (c[..., :d] + r > self.ws_hi)).any(axis=(-1, -2))

    def _collisions(self, c: np.ndarray, stop_early: bool = False) -> tuple[bool, bool]:
        """(obstacle, self) collision of one configuration's sphere centres c [S, 3]; with
        `stop_early`, the self test is skipped once an obstacle collision is found."""
        if self._single is not None:
            if not self._obst_objs:
                return False, False
            self._single.setTranslation(c[0])
            cdata = fcl.CollisionData()
            self._obst.collide(self._single, cdata, _first_hit)
            return cdata.result.is_collision, False
        for o, x in zip(self._robot_objs, c, strict=True):
            o.setTranslation(x)
        self._robot.update()
        obstacle = bool(self._obst_objs) and self._collide(self._robot, self._obst)
        s = self._self
        if s is None or (obstacle and stop_early):
            return obstacle, False
        if s["own"] is not None:
            for o, x in zip(s["own"], c[s["own_idx"]], strict=True):
                o.setTranslation(x)
        s["upper"].update()
        s["link4"].update()
        s["lower"].update(s["link2"])
        selfc = self._collide(s["upper"], s["lower"]) or self._collide(s["link4"], s["base"])
        return obstacle, selfc

    def _check_q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.ndim == 0 or q.shape[-1] != self.robot.dof:
            raise UserError(f"{self.robot.name} configurations have {self.robot.dof} values, "
                            f"got shape {list(q.shape)}")
        if not np.all(np.isfinite(q)):
            raise UserError("configuration contains NaN or infinite values")
        return q

    # ---- API -------------------------------------------------------------------------------------
    def config_flags(self, q: np.ndarray, chunk: int = 4096):
        """Collision flags (obstacle, self, workspace), numpy bool [M] each, for q [M, dof]."""
        q = self._check_q(q).reshape(-1, self.robot.dof)
        M = len(q)
        obstacle = np.zeros(M, dtype=bool)
        selfc = np.zeros(M, dtype=bool)
        workspace = np.zeros(M, dtype=bool)
        for start in range(0, M, chunk):
            c = self.centers(q[start:start + chunk])
            workspace[start:start + len(c)] = self._workspace(c)
            for i, ci in enumerate(c):
                obstacle[start + i], selfc[start + i] = self._collisions(ci)
        return obstacle, selfc, workspace

    def is_valid(self, q) -> bool:
        """One configuration [dof]: inside the joint limits (1e-6 tolerance) and collision-free.

        Written for per-call speed (the OMPL state validity checker): plain floats for the limits
        and, for the point mass, for the workspace test; numpy only on the Panda's sphere array.
        """
        try:
            v = [float(x) for x in q]
        except (TypeError, ValueError) as e:
            raise UserError(f"is_valid takes one configuration of {self.robot.dof} values: {e}") from None
        if len(v) != self.robot.dof:
            raise UserError(f"{self.robot.name} configurations have {self.robot.dof} values, got {len(v)}")
        if not all(map(math.isfinite, v)):
            raise UserError("configuration contains NaN or infinite values")
        for x, lo, hi in zip(v, self._q_lo_list, self._q_hi_list, strict=True):
            if x < lo or x > hi:
                return False
        if self._single is not None:  # point mass: PointMass.spheres is the identity, no torch needed
            r = self._single_r
            for x, lo, hi in zip(v, self._ws_lo_list, self._ws_hi_list, strict=True):
                if x - r < lo or x + r > hi:
                    return False
            c = np.array([(*v, 0.0)] if self.dim == 2 else [v])
        else:
            c = self.centers([v])[0]
            if self._workspace(c):
                return False
        return not any(self._collisions(c, stop_early=True))
