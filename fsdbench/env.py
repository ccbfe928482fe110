"""Environment model: a robot, workspace limits, fixed obstacles and unseen extra obstacles."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fsdbench.errors import UserError
from fsdbench.geometry.primitives import ObstacleSet

SETTINGS = ("train", "extra")


@dataclass(frozen=True)
class Environment:
    name: str
    robot_name: str
    workspace: tuple[tuple[float, ...], tuple[float, ...]]  # (lower corner, upper corner)
    fixed: ObstacleSet
    extra: ObstacleSet
    description: str = ""
    #: per profile, DatasetConfig fields on top of the profile's own (`dataset_config`): what an
    #: environment needs that its robot's defaults do not give it (dense2d's cpu profile: 1000 contexts)
    dataset_defaults: dict = field(default_factory=dict, compare=False)
    #: per profile, the training compute (TFLOP, forward + backward) every learned planner gets here
    #: unless a run sets its own steps or budget: one budget for a fair comparison
    #: (docs/decisions.md: matched-budgets)
    train_budget_tflop: dict = field(default_factory=dict, compare=False)
    _robot: list = field(default_factory=list, compare=False, repr=False)

    @property
    def robot(self):
        from fsdbench.geometry.robots import make_robot

        if not self._robot:
            self._robot.append(make_robot(self.robot_name))
        return self._robot[0]

    @property
    def dof(self) -> int:
        return self.robot.dof

    def dataset_config(self, profile: str, **overrides):
        """The expert-dataset config of `profile` for this environment: the robot's defaults, then
        this environment's `dataset_defaults`, then `overrides` (None values are ignored)."""
        from fsdbench.config import DatasetConfig

        given = {k: v for k, v in overrides.items() if v is not None}
        return DatasetConfig.for_env(profile, self.robot_name, **{**self.dataset_defaults.get(profile, {}), **given})

    def obstacles(self, setting: str) -> ObstacleSet:
        check_setting(setting)
        return self.fixed if setting == "train" else self.fixed.union(self.extra)

    def workspace_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.workspace[0], dtype=np.float64), np.array(self.workspace[1], dtype=np.float64)


def check_setting(setting: str) -> str:
    if setting not in SETTINGS:
        raise UserError(f"unknown setting '{setting}'; valid: {', '.join(SETTINGS)}")
    return setting
