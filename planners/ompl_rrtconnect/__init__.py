"""`ompl-rrtconnect`: a classical reference row, the dataset pipeline's own planner without GPMP.

One OMPL RRTConnect run per sample (the dataset profile's range, iteration cap and time limit, edges
and states checked at the dataset's clearance in the query's own setting, extra obstacles
included), then OMPL's path simplification (`PathSimplifier.simplifyMax`: shortcutting, vertex
reduction, smoothing), then the simplified polyline written as N waypoints on the same polyline
(`polyline_to_trajectory`, every vertex kept). A run that finds no path returns the straight line,
which the checker then scores as it is. Nothing to train.

Reproducibility: OMPL seeds every RNG from one process-wide generator that can be seeded once,
before its first RNG exists; the planner seeds it on first use (`--seed`, default 0), so the
samples of one process are reproducible given the order of its queries, not query by query.
"""

from __future__ import annotations

import time

import numpy as np

from fsdbench.planner import Planner, Problem

_SEEDED: list[int] = []


class OMPLRRTConnectPlanner(Planner):
    name = "ompl-rrtconnect"
    description = "OMPL RRTConnect + path simplification per sample (the dataset's planner, no GPMP)"
    table_block = "classical"
    supported_N = None
    #: `fsdbench bench` times this many samples and scales to 100
    bench_samples = 5

    def _setup(self, setting: str):
        from fsdbench.config import DatasetConfig
        from fsdbench.data.dataset import _state_checker
        from fsdbench.data.ompl_rrt import RRTConnectPlanner, seed_ompl
        from fsdbench.geometry.validity import ValidityChecker

        if not _SEEDED:
            seed_ompl(int(self.options.get("seed", 0)))
            _SEEDED.append(int(self.options.get("seed", 0)))
        robot = self.env.robot
        cfg = DatasetConfig.for_env(str(self.options.get("profile", "cpu")), robot.name)
        cutoff = ValidityChecker(self.env, setting, margin=robot.dataset_cutoff)
        rrt = RRTConnectPlanner(robot.q_lower, robot.q_upper,
                                _state_checker(self.env, setting, robot.dataset_cutoff, cutoff),
                                cutoff.segment_valid, cfg.rrt_range)
        return rrt, cfg

    def settings(self, guide: bool) -> dict:
        from fsdbench.config import DatasetConfig

        cfg = DatasetConfig.for_env(str(self.options.get("profile", "cpu")), self.env.robot.name)
        return {**super().settings(guide), "rrt_range": cfg.rrt_range, "rrt_max_iterations": cfg.rrt_max_iterations,
                "rrt_time_limit": cfg.rrt_time_limit, "clearance": self.env.robot.dataset_cutoff,
                "simplify": "simplifyMax", "resample": "polyline"}

    def plan(self, problem: Problem, n_samples: int, N: int, guide: bool = False) -> np.ndarray:
        from fsdbench.data.resample import polyline_to_trajectory

        self.check_N(N)
        rrt, cfg = self._setup(problem.setting)
        out, self.sample_seconds, self.found = [], [], []
        for _ in range(n_samples):
            t0 = time.perf_counter()
            res = rrt.solve(problem.q_start, problem.q_goal, cfg.rrt_max_iterations, cfg.rrt_time_limit,
                            simplify="max")
            path = np.stack([problem.q_start, problem.q_goal]) if res.path is None else res.path
            traj = polyline_to_trajectory(path, N)
            traj[0], traj[-1] = problem.q_start, problem.q_goal
            out.append(traj)
            self.sample_seconds.append(time.perf_counter() - t0)
            self.found.append(res.path is not None)
        return np.stack(out)
