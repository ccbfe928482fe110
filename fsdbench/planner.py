"""The planner interface shared by every planner plugin."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fsdbench.env import Environment, check_setting
from fsdbench.errors import UserError


@dataclass(frozen=True)
class Problem:
    """One start-goal query in an environment setting."""

    env: Environment
    setting: str
    q_start: np.ndarray
    q_goal: np.ndarray

    def __post_init__(self):
        check_setting(self.setting)
        object.__setattr__(self, "q_start", self.env.robot.validate_q(self.q_start))
        object.__setattr__(self, "q_goal", self.env.robot.validate_q(self.q_goal))


class Planner:
    """Base class. Subclasses set `name`, `description` and implement `plan`.

    `plan(problem, n_samples, N, guide)` returns an array [n_samples, N, dof] whose first and last
    waypoints are exactly q_start and q_goal.
    """

    name: str = ""
    description: str = ""
    learned: bool = False
    #: its block of the tables (fsdbench.evaluation.tables.method_block) when it is not one of the
    #: paper's Table I methods: "extension" (Table I, beside the paper's), "ablation" (Table II's
    #: variants), "classical" (Table I's classical reference block, with planning time per sample)
    #: or "reference" (a sanity planner that `eval --methods all` leaves out)
    table_block: str = "extension"
    #: resolutions the planner supports; None means any N >= 3
    supported_N: tuple[int, ...] | None = None

    def __init__(self, env: Environment, **options):
        self.env = env
        self.options = options

    def supports(self, N: int) -> bool:
        return N >= 3 and (self.supported_N is None or N in self.supported_N)

    def check_N(self, N: int) -> None:
        if not self.supports(N):
            valid = "any N >= 3" if self.supported_N is None else ", ".join(map(str, self.supported_N))
            raise UserError(f"planner '{self.name}' does not support N={N}; supported: {valid}")

    def settings(self, guide: bool) -> dict:
        """Everything besides the checkpoint that shapes `plan`'s output (JSON-able); planners with
        tuned defaults (guidance, sampler) add them, so a changed default redoes stored rows."""
        return {"options": {k: self.options[k] for k in sorted(self.options)}}

    @staticmethod
    def without_later_defaults(settings: dict, later: dict) -> dict:
        """`settings` less the keys of options added after rows were stored (`later`: key -> the
        value that reproduces the behaviour before the option), while they hold that value, so those
        rows keep matching the settings id."""
        return {k: v for k, v in settings.items() if k not in later or later[k] != v}

    def settings_id(self, guide: bool) -> str:
        import hashlib
        import json

        blob = json.dumps(self.settings(guide), sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def plan(self, problem: Problem, n_samples: int, N: int, guide: bool = False) -> np.ndarray:
        raise NotImplementedError
