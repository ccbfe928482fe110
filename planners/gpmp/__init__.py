"""`gpmp`: the GTSAM GPMP core (fsdbench.gpmp) used directly as a planner; nothing to train.

For n samples: n initial trajectories drawn from the GP prior around the constant-velocity straight
line (`sample_prior_initialisations`, mp_baselines' standalone GPMP2 initialisation,
mpd-reference §8.1), each optimised by Levenberg–Marquardt in the query's own setting (training
obstacles, or training + extra obstacles) with N support states, so N = 1024 optimises 1024 states
per trajectory. Parameters are the per-robot GPMP2 values of `GPMPConfig.for_robot` (§7.2;
docs/decisions.md: gpmp-defaults); the support points span the same 5 s at every N (dt = 5/(N − 1)).

By default the n trajectories are optimised one graph each (`joint=False`): each stops on its own
convergence test and has its own LM damping; `joint=True` puts all of them in one graph (one batched
collision pass per linearisation, but one damping and stopping rule for all).
"""

from __future__ import annotations

import numpy as np

from fsdbench.planner import Planner, Problem


class GPMPPlanner(Planner):
    name = "gpmp"
    description = "GPMP2-style GP trajectory optimisation (GTSAM factor graph) from GP-prior initialisations"
    learned = False
    supported_N = None
    #: `fsdbench bench` times this many samples and scales to 100 (each sample is its own graph)
    bench_samples = 10
    #: option name -> GPMPConfig field
    config_options = ("max_iters", "sigma_gp", "sigma_obst", "sigma_gp_init", "obst_eps", "optimizer",
                      "duration", "relative_error_tol", "absolute_error_tol")

    def config(self, N: int):
        from fsdbench.gpmp import GPMPConfig

        overrides = {k: self.options[k] for k in self.config_options if k in self.options}
        return GPMPConfig.for_env(self.env, n_support=int(N), **overrides)

    def plan(self, problem: Problem, n_samples: int, N: int, guide: bool = False) -> np.ndarray:
        from fsdbench import gpmp

        self.check_N(N)
        cfg = self.config(N)
        rng = np.random.default_rng(int(self.options.get("seed", 0)))
        pos, vel = gpmp.sample_prior_initialisations(problem.q_start, problem.q_goal, N, n_samples, cfg, rng,
                                                     return_velocities=True)
        res = gpmp.optimize_many(self.env, problem.setting, problem.q_start, problem.q_goal, pos, cfg,
                                 init_velocities=vel, joint=bool(self.options.get("joint", False)))
        out = np.asarray(res.positions, dtype=np.float64)
        if not np.isfinite(out).all():  # a diverged optimisation falls back to its initialisation
            bad = ~np.isfinite(out).all(axis=(1, 2))
            out[bad] = pos[bad]
        out[:, 0], out[:, -1] = problem.q_start, problem.q_goal
        self.last_result = res
        return out
