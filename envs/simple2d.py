"""Simple2D: point mass among 15 discs; extra: 9 discs + 3 boxes (environments.md §3)."""

from envs._discs import DENSE2D_DISCS, DISC_RADIUS, WORKSPACE_2D
from fsdbench.env import Environment
from fsdbench.geometry.primitives import Box, ObstacleSet, Sphere

EXTRA_DISCS = [((-0.15, 0.15), 0.05), ((-0.075, -0.85), 0.1), ((-0.1, -0.1), 0.1), ((0.45, -0.1), 0.1),
               ((0.5, 0.35), 0.1), ((-0.6, -0.85), 0.1), ((0.05, 0.85), 0.1), ((-0.8, 0.15), 0.1),
               ((0.8, -0.8), 0.1)]
EXTRA_BOXES = [((0.45, -0.1), (0.2, 0.2)), ((-0.25, -0.5), (0.15, 0.15)), ((0.8, 0.1), (0.15, 0.15))]


def make_env() -> Environment:
    discs = [c for i, c in enumerate(DENSE2D_DISCS) if i != 10]
    fixed = ObstacleSet(2, spheres=tuple(Sphere(c, DISC_RADIUS, f"disc{i}") for i, c in enumerate(discs)))
    extra = ObstacleSet(
        2,
        spheres=tuple(Sphere(c, r, f"extra_disc{i}") for i, (c, r) in enumerate(EXTRA_DISCS)),
        boxes=tuple(Box(c, s, f"extra_box{i}") for i, (c, s) in enumerate(EXTRA_BOXES)),
    )
    return Environment("simple2d", "pointmass", WORKSPACE_2D, fixed, extra,
                       "2D point robot, sparse discs", train_budget_tflop={"cpu": 28.48})
