"""Dense2D: point mass among 16 discs and 14 boxes; extra: 3 discs + 4 boxes (environments.md §4)."""

from envs._discs import DENSE2D_DISCS, DISC_RADIUS, WORKSPACE_2D
from fsdbench.env import Environment
from fsdbench.geometry.primitives import Box, ObstacleSet, Sphere

FIXED_BOX_CENTERS = [
    (0.607782, 0.195124), (0.557531, 0.550884), (-0.33523, -0.688752), (-0.657263, 0.318279),
    (-0.664594, -0.016457), (0.816599, -0.19856), (-0.822225, -0.644858), (-0.285599, -0.368415),
    (-0.894646, 0.896245), (-0.239944, 0.602106), (-0.006194, 0.845617), (0.305104, -0.366199),
    (-0.10704, 0.131895), (0.715638, -0.692335),
]
EXTRA_DISCS = [((-0.4, 0.1), 0.075), ((-0.075, -0.85), 0.1), ((-0.1, -0.1), 0.075)]
EXTRA_BOXES = [((0.45, -0.1), (0.2, 0.2)), ((0.35, 0.35), (0.1, 0.15)), ((-0.6, -0.85), (0.1, 0.25)),
               ((-0.65, -0.25), (0.15, 0.1))]


def make_env() -> Environment:
    fixed = ObstacleSet(
        2,
        spheres=tuple(Sphere(c, DISC_RADIUS, f"disc{i}") for i, c in enumerate(DENSE2D_DISCS)),
        boxes=tuple(Box(c, (0.2, 0.2), f"box{i}") for i, c in enumerate(FIXED_BOX_CENTERS)),
    )
    extra = ObstacleSet(
        2,
        spheres=tuple(Sphere(c, r, f"extra_disc{i}") for i, (c, r) in enumerate(EXTRA_DISCS)),
        boxes=tuple(Box(c, s, f"extra_box{i}") for i, (c, s) in enumerate(EXTRA_BOXES)),
    )
    # 28.48 TFLOP of training for every learned planner on the cpu profile: 10,000 FSD-MP steps, where
    # its validation curve has flattened (docs/decisions.md: matched-budgets)
    return Environment("dense2d", "pointmass", WORKSPACE_2D, fixed, extra,
                       "2D point robot, dense discs and boxes", train_budget_tflop={"cpu": 28.48})
