"""Warehouse (variant A, dist_robot_to_table = 0.10): table, shelves; extra: 2 boxes (environments.md §6)."""

from fsdbench.env import Environment
from fsdbench.geometry.primitives import Box, ObstacleSet

# World-frame boxes (centre, full size), derived in the reference from the table/shelf definitions.
FIXED = [
    ("table", (0.55, 0.0, -0.4), (0.9, 0.56, 0.8)),
    ("shelf_left_panel", (0.11, 0.57, 0.225), (0.02, 0.28, 2.05)),
    ("shelf_right_panel", (0.89, 0.57, 0.225), (0.02, 0.28, 2.05)),
    ("shelf_back_panel", (0.5, 0.72, 0.225), (0.76, 0.02, 2.05)),
    ("shelf_bottom", (0.5, 0.57, -0.7925), (0.76, 0.28, 0.015)),
    ("shelf_top", (0.5, 0.57, 1.2425), (0.76, 0.28, 0.015)),
    ("shelf_board1", (0.5, 0.57, 0.0275), (0.76, 0.28, 0.015)),
    ("shelf_board2", (0.5, 0.57, 0.2575), (0.76, 0.28, 0.015)),
    ("shelf_board3", (0.5, 0.57, 0.5125), (0.76, 0.28, 0.015)),
    ("shelf_board4", (0.5, 0.57, 0.7375), (0.76, 0.28, 0.015)),
    ("shelf_board5", (0.5, 0.57, 0.9625), (0.76, 0.28, 0.015)),
    ("small_shelf", (0.5, -0.6, -0.27), (0.8, 0.28, 1.06)),
]
EXTRA = [
    ("extra_box0", (0.95, 0.10, 0.125), (0.10, 0.25, 0.25)),
    ("extra_box1", (0.60, -0.15, 0.25), (0.25, 0.25, 0.50)),
]


def make_env() -> Environment:
    fixed = ObstacleSet(3, boxes=tuple(Box(c, s, n) for n, c, s in FIXED))
    extra = ObstacleSet(3, boxes=tuple(Box(c, s, n) for n, c, s in EXTRA))
    return Environment("warehouse", "panda", ((-1.0, -1.0, -1.0), (1.5, 1.0, 1.5)), fixed, extra,
                       "Franka Panda at a table with shelves", train_budget_tflop={"cpu": 37.38})
