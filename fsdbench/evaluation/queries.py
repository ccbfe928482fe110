"""Fixed start-goal query sets per environment: `eval` (tables) and `val` (tuning, learning curves).

Seeds are derived from a namespace disjoint from the dataset seeds. Start and goal are collision-free
in the `extra` setting (so one set serves both settings) with the dataset cutoff margin, and farther
apart than the environment's threshold. Sets are cached under <workdir>/queries with a checksum.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np

from fsdbench.errors import UserError

QUERY_VERSION = 1
KINDS = ("eval", "val")


def query_seed(env_name: str, kind: str) -> int:
    h = hashlib.sha256(f"fsdbench-queries:v{QUERY_VERSION}:{kind}:{env_name}".encode()).digest()
    return int.from_bytes(h[:4], "little")


def generate(env, kind: str, count: int) -> tuple[np.ndarray, np.ndarray]:
    from fsdbench.data.dataset import sample_start_goal
    from fsdbench.geometry.validity import ValidityChecker

    if kind not in KINDS:
        raise UserError(f"unknown query set '{kind}'; valid: {', '.join(KINDS)}")
    robot = env.robot
    checker = ValidityChecker(env, "extra", margin=robot.dataset_cutoff)
    rng = np.random.default_rng(query_seed(env.name, kind))
    starts, goals = [], []
    for _ in range(count):
        s, g = sample_start_goal(checker, robot, rng, 5000, robot.start_goal_threshold)
        starts.append(s)
        goals.append(g)
    return np.array(starts), np.array(goals)


def load(env, kind: str = "eval", count: int = 120) -> tuple[np.ndarray, np.ndarray]:
    """The first `count` queries of the environment's fixed set (generated once, then cached)."""
    from fsdbench.runtime import workdir

    path = workdir() / "queries" / f"{env.name}-{kind}-v{QUERY_VERSION}.json"
    if path.exists():
        rec = json.loads(path.read_text())
        body = json.dumps({"start": rec["start"], "goal": rec["goal"]})
        if rec.get("sha256") == hashlib.sha256(body.encode()).hexdigest() and len(rec["start"]) >= count:
            return np.array(rec["start"])[:count], np.array(rec["goal"])[:count]
    n = max(count, 120)
    s, g = generate(env, kind, n)
    body = json.dumps({"start": s.tolist(), "goal": g.tolist()})
    from fsdbench.data.storage import write_json

    write_json(path, {"env": env.name, "kind": kind, "version": QUERY_VERSION, "seed": query_seed(env.name, kind),
                      "start": s.tolist(), "goal": g.tolist(),
                      "sha256": hashlib.sha256(body.encode()).hexdigest()})
    return s[:count], g[:count]
