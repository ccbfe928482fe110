"""Cost guidance: a differentiable, resolution-invariant trajectory cost for guided sampling.

J(x) = ∫₀¹ [collision(x(τ)) + w_l limits(x(τ))] dτ + w_s ∫₀¹ ‖ẋ(τ)‖² dτ, as quadratures over the
guidance grid (a mean over waypoints, not a sum), so the gradient does not grow with N
(function-space-notes §6). limits(q) = Σ_j relu(lo_j + ε − q_j) + relu(q_j − hi_j + ε) keeps guided
samples inside the joint limits (as MPD-Splines' cost does): collision guidance alone pushes Panda
joints past them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from fsdbench.env import Environment
from fsdbench.geometry.validity import collision_cost, joint_limit_excess


@dataclass(frozen=True)
class GuideConfig:
    """Guidance settings; the defaults come from a sweep on simple2d's validation queries (extra
    setting), and FSD-MP overrides some per environment (docs/decisions.md: guide-config,
    fsdmp-guidance)."""

    weight: float = 10.0  # step size on the clean estimate (normalised coefficient units)
    clip: float = 1.0  # max norm of the preconditioned step per sample
    start_fraction: float = 1.0  # guidance active over the last fraction of the DDIM steps
    inner_steps: int = 5
    extra_steps: int = 4  # noise-free guide-only steps at t = 0 after the chain (as MPD)
    margin: float = 0.03  # clearance targeted by the collision hinge
    smooth_weight: float = 0.0
    limits_weight: float = 0.0  # joint-limit hinge weight (0: off)
    limits_margin: float = 0.03  # ε of the joint-limit hinge (rad)
    # waypoints on which the cost is evaluated (0: the sampling grid N). The state is K sine
    # coefficients, so any grid that resolves K modes gives their gradient; a fixed grid makes
    # guidance cost independent of N
    grid: int = 0

    #: fields added after results were stored, with their off values (Planner.without_later_defaults)
    LATER_FIELDS = {"limits_weight": 0.0, "limits_margin": 0.03, "grid": 0}

    def cost_grid(self, N: int) -> int:
        return N if self.grid <= 0 else min(N, self.grid)


class TrajectoryCost:
    def __init__(self, env: Environment, setting: str, margin: float, smooth_weight: float = 0.0,
                 limits_weight: float = 0.0, limits_margin: float = 0.03):
        self.env, self.setting, self.margin, self.smooth_weight = env, setting, margin, smooth_weight
        self.limits_weight, self.limits_margin = limits_weight, limits_margin

    @classmethod
    def from_config(cls, env: Environment, setting: str, cfg: GuideConfig) -> TrajectoryCost:
        return cls(env, setting, cfg.margin, cfg.smooth_weight, cfg.limits_weight, cfg.limits_margin)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Cost per trajectory [B] for trajectories [B, N, dof] (differentiable)."""
        per_point = collision_cost(self.env, self.setting, x, margin=self.margin)
        if self.limits_weight:
            below, above = joint_limit_excess(self.env.robot, x, self.limits_margin)
            per_point = per_point + self.limits_weight * (below + above).sum(dim=-1)
        c = per_point.mean(dim=-1)
        if self.smooth_weight:
            N = x.shape[1]
            vel = (x[:, 1:] - x[:, :-1]) * (N - 1)
            c = c + self.smooth_weight * (vel ** 2).sum(-1).mean(-1)
        return c
