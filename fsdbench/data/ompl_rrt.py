"""OMPL RRTConnect with the project's validity checker.

States are tested by `state_valid` (single configuration) and edges by a batched MotionValidator
that checks every configuration along the edge at the checker's C-space step, all at once.

Determinism: OMPL seeds every RNG instance from one process-wide generator that can only be seeded
before the first RNG exists, so a caller that needs reproducible paths runs each context in a fresh
process and calls `seed_ompl` first (see fsdbench.data.dataset). Termination is by a planner-loop
iteration count (deterministic), with a wall-clock cap as a safety net; a run the cap stopped
depends on the host's speed and says so (`RRTResult.capped`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


def seed_ompl(seed: int) -> None:
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_ERROR)
    ou.RNG.setSeed(int(seed) % (2**31 - 1) + 1)


@dataclass
class RRTResult:
    path: np.ndarray | None  # [m, dof] waypoints, or None when no exact solution was found
    seconds: float
    iterations: int
    edge_checks: int
    capped: bool = False  # stopped by the wall-clock cap, not the iteration count: host-dependent


class RRTConnectPlanner:
    """One OMPL RRTConnect set-up for a joint-space box, reused across runs and queries."""

    def __init__(self, q_lower: np.ndarray, q_upper: np.ndarray,
                 state_valid: Callable[[np.ndarray], bool],
                 edge_valid: Callable[[np.ndarray, np.ndarray], bool],
                 planner_range: float = 0.0):
        from ompl import base as ob
        from ompl import geometric as og

        self.dof = len(q_lower)
        space = ob.RealVectorStateSpace(self.dof)
        bounds = ob.RealVectorBounds(self.dof)
        for i in range(self.dof):
            bounds.setLow(i, float(q_lower[i]))
            bounds.setHigh(i, float(q_upper[i]))
        space.setBounds(bounds)
        self._space = space
        self.ss = og.SimpleSetup(space)
        dof = self.dof

        def is_valid(state) -> bool:
            return bool(state_valid(np.fromiter((state[i] for i in range(dof)), float, dof)))

        self.ss.setStateValidityChecker(is_valid)
        si = self.ss.getSpaceInformation()
        # the validator lives inside OMPL's SpaceInformation, where Python's collector cannot see;
        # a reference back to this object would keep the whole set-up alive after its last use
        self._edge_count = edge_count = [0]

        class BatchedMotionValidator(ob.MotionValidator):
            def checkMotion(self, s1, s2, *args):  # noqa: N802 (OMPL API name)
                edge_count[0] += 1
                a = np.fromiter((s1[i] for i in range(dof)), float, dof)
                b = np.fromiter((s2[i] for i in range(dof)), float, dof)
                return bool(edge_valid(a, b))

        self._mv = BatchedMotionValidator(si)
        si.setMotionValidator(self._mv)
        self.si = si
        self.planner = og.RRTConnect(si)
        if planner_range > 0:
            self.planner.setRange(float(planner_range))
        self.ss.setPlanner(self.planner)

    @property
    def edge_checks(self) -> int:
        """Edges the validator checked in the last `solve`."""
        return self._edge_count[0]

    def solve(self, q_start: np.ndarray, q_goal: np.ndarray, max_iterations: int,
              time_limit: float, simplify: str | None = None) -> RRTResult:
        """One run; `simplify` post-processes the found path with OMPL's `PathSimplifier`, every
        new edge checked by the same validator: "shortcut" (`reduceVertices`, then `partialShortcutPath`:
        the path pulled taut within its corridor) or "max" (`simplifyMax`: those until no gain, then
        B-spline smoothing; on the Panda about 3 s per path against 0.4 s)."""
        from ompl import base as ob
        from ompl import geometric as og

        self.ss.clear()
        start = self.si.allocState()
        goal = self.si.allocState()
        for i in range(self.dof):
            start[i] = float(q_start[i])
            goal[i] = float(q_goal[i])
        self.ss.setStartAndGoalStates(start, goal)
        count = [0]
        t0 = time.perf_counter()
        deadline = t0 + time_limit

        capped = [False]

        def stop() -> bool:
            count[0] += 1
            if count[0] > max_iterations:
                return True
            capped[0] = time.perf_counter() > deadline
            return capped[0]

        self._edge_count[0] = 0
        self.ss.solve(ob.PlannerTerminationCondition(stop))
        path = None
        if self.ss.haveExactSolutionPath():
            p = self.ss.getSolutionPath()
            if simplify == "shortcut":
                simplifier = og.PathSimplifier(self.si)
                simplifier.reduceVertices(p)
                simplifier.partialShortcutPath(p)
            elif simplify == "max":
                og.PathSimplifier(self.si).simplifyMax(p)
            elif simplify is not None:
                raise ValueError(f"simplify must be None, 'shortcut' or 'max', got {simplify!r}")
            path = np.array([[p.getState(i)[j] for j in range(self.dof)] for i in range(p.getStateCount())])
        return RRTResult(path, time.perf_counter() - t0, count[0], self.edge_checks, capped[0])
