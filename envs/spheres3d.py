"""Spheres3D: Panda among 10 spheres; extra: 4 spheres (environments.md §5)."""

from fsdbench.env import Environment
from fsdbench.geometry.primitives import ObstacleSet, Sphere

FIXED = [(-0.4, 0.4, 0.85), (-0.45, -0.35, 0.45), (-0.55, 0.25, 0.0), (0.55, 0.45, 0.0), (0.65, 0.45, 0.55),
         (0.75, -0.5, 0.25), (0.3, -0.45, 0.5), (0.45, 0.1, 0.9), (0.1, -0.4, 0.0), (0.1, 0.55, 0.35)]
EXTRA = [(0.0, 0.5, 0.5), (0.0, -0.5, 0.0), (-0.25, -0.5, 0.5), (-0.25, 0.0, 0.75)]


def make_env() -> Environment:
    fixed = ObstacleSet(3, spheres=tuple(Sphere(c, 0.15, f"sphere{i}") for i, c in enumerate(FIXED)))
    extra = ObstacleSet(3, spheres=tuple(Sphere(c, 0.15, f"extra_sphere{i}") for i, c in enumerate(EXTRA)))
    return Environment("spheres3d", "panda", ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)), fixed, extra,
                       "Franka Panda among spheres", train_budget_tflop={"cpu": 9.345})
