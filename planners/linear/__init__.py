"""`linear`: the straight line from start to goal (exercises the interface, registry and checker)."""

from __future__ import annotations

import numpy as np

from fsdbench.planner import Planner, Problem


class LinearPlanner(Planner):
    name = "linear"
    description = "Straight line in configuration space from start to goal (reference / smoke test)"
    table_block = "reference"

    def plan(self, problem: Problem, n_samples: int, N: int, guide: bool = False) -> np.ndarray:
        self.check_N(N)
        tau = np.linspace(0.0, 1.0, N)[:, None]
        line = (1 - tau) * problem.q_start + tau * problem.q_goal
        line[0], line[-1] = problem.q_start, problem.q_goal
        return np.repeat(line[None], n_samples, axis=0)
