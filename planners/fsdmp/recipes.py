"""FSD-MP's defaults as data: per robot, per (profile, environment), per planner variant.

Every measured default names the entry of docs/decisions.md that chose it (`decision`), with its
reason in one line. `FSDMPPlanner` and its variants read these tables and nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any


@dataclass(frozen=True)
class Recipe:
    """The training defaults of one planner on one environment at one profile, on top of the
    robot's model defaults: FSDConfig overrides, training steps, and the number of the dataset's
    contexts to train on (None: all). No cpu recipe pins its steps: every learned planner trains the
    environment's budget there (`Environment.train_budget_tflop`; docs/decisions.md: matched-budgets)."""

    model: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    steps: int | None = None
    contexts: int | None = None
    reason: str = ""
    decision: str = ""

    def __post_init__(self):
        object.__setattr__(self, "model", MappingProxyType(dict(self.model)))


@dataclass(frozen=True)
class Default:
    """One measured default value, with its one-line reason and its docs/decisions.md entry."""

    value: Any
    reason: str
    decision: str


#: the DDIM sampler's settings (fsdbench.diffusion.sampling)
SAMPLER = {
    "steps": Default(25, "the paper's 25 DDIM steps", "fsdmp-sampler"),
    "eta": Default(1.0, "re-noising from x̂₀ at every step beat η = 0 and 0.5 on validation", "fsdmp-sampler"),
    "rho": Default(1.0, "time spacing ρ = 2, 3 gave no consistent gain beyond the noise", "fsdmp-sampler"),
    "noise_scale": Default(1.0, "a lower temperature buys validity by losing diversity: a trade, kept off",
                           "fsdmp-sampler"),
    "clamp_x0": Default(False, "MPD's x̂₀ clamp to the data range: +0.5 points on spheres3d, within the noise",
                        "fsdmp-sampler"),
}

#: FSDConfig defaults per robot (every variant and profile)
ROBOT_MODEL = {
    "panda": Default({"target": "v", "pos_features": 0, "fourier_features": 0},
                     "the x0 network corrupts nearly clean inputs on the Panda; v from the paper's inputs does not",
                     "fsdmp-panda-target"),
}

#: training augmentation per robot: (time reversal, segments per path), splices per path
AUGMENTATION = {
    "pointmass": Default((True, 2), "reversal + 2 segments raised simple2d's validation rate", "fsdmp-augmentation"),
}
SEGMENT_MIN = 0.4  # shortest segment, as a fraction of the path's duration (fsdbench.data.augment)
SPLICES: dict[str, Default] = {}  # splicing paths gave no gain beyond the noise (fsdmp-augmentation)

#: guidance settings per environment on top of GuideConfig
GUIDANCE = {
    "simple2d": Default({"extra_steps": 80}, "the validation curve flattens at 80 guide-only steps",
                        "fsdmp-guidance"),
    "dense2d": Default({"weight": 2.0, "extra_steps": 160}, "stronger steps push samples into neighbours",
                       "fsdmp-guidance"),
    "spheres3d": Default({"weight": 2.0, "limits_weight": 5.0, "grid": 128, "extra_steps": 160},
                         "the joint-limit hinge keeps guided joints in range", "fsdmp-guidance"),
    "warehouse": Default({"weight": 20.0, "limits_weight": 5.0, "grid": 128, "extra_steps": 20},
                         "the curve flattens at 20 guide-only steps", "fsdmp-guidance"),
}

#: planner -> profile -> environment -> Recipe, on top of the planner's swapped part (fsdmp-cl's
#: collision term, weight 10: docs/decisions.md: fsdmp-cl-weight). A variant without an entry of its
#: own takes its base planner's (`FSDMPPlanner.recipe_base`). The smoke and paper profiles have none: FSDConfig's
#: defaults, the paper's network and loss.
RECIPES: dict[str, dict[str, dict[str, Recipe]]] = {
    "fsdmp-cl": {"cpu": {
        "simple2d": Recipe(model={"collision_loss_tmax": 0.6, "fourier_features": 64},
                           reason="the term on t < 0.6 and 64 Fourier features won on validation",
                           decision="fsdmp-cl-simple2d"),
        "dense2d": Recipe(model={"collision_loss_rollout": 0.2, "width": 128},
                          reason="rollout inputs and width 128 won on validation",
                          decision="fsdmp-cl-dense2d"),
    }},
}
# Table II's variants take fsdmp's recipe (`recipe_base`) and, as every learned planner, the
# environment's budget
