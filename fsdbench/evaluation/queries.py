"""Fixed start-goal query streams per environment: `eval` (tables) and `val` (tuning, learning curves).

A stream is drawn once from a seed in a namespace disjoint from the dataset seeds: start and goal
collision-free in the `extra` setting with the dataset cutoff margin, and farther apart than the
environment's threshold. Streams are cached under <workdir>/queries with a checksum. A query is
named by its index in the stream, in the results store as everywhere else.

The evaluation uses a *query set*, a filter on the stream:
- `reference` (default): the queries whose start and goal also clear the reference's inference
  cutoff (0.05 beyond the collision radius; mpd-reference §5.1) in the cell's setting. The stream
  is a rejection sampler, so these are distributed exactly as the reference's own test queries.
  On the Panda the dataset cutoff is the same 0.05 and every query passes; on the point mass
  (dataset cutoff 0.02) about half do.
- `dataset`: every query of the stream (what fsdbench evaluated before the filter existed).
"""

from __future__ import annotations

import hashlib
import json

import numpy as np

from fsdbench.errors import UserError

QUERY_VERSION = 1
KINDS = ("eval", "val")
QUERY_SETS = ("reference", "dataset")
#: the stream grows (by doubling) up to this length to find enough queries of a filtered set
MAX_STREAM = 8000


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


def check_query_set(query_set: str) -> None:
    if query_set not in QUERY_SETS:
        raise UserError(f"unknown query set '{query_set}'; valid: {', '.join(QUERY_SETS)}")


def endpoints_clear(env, setting: str, starts: np.ndarray, goals: np.ndarray, margin: float) -> np.ndarray:
    """Whether start and goal both lie more than `margin` beyond the collision radius (bool mask)."""
    from fsdbench.geometry.validity import ValidityChecker

    checker = ValidityChecker(env, setting, margin=margin)
    return checker.configs_valid(np.asarray(starts)) & checker.configs_valid(np.asarray(goals))


def in_set(env, setting: str, starts: np.ndarray, goals: np.ndarray, query_set: str = "reference") -> np.ndarray:
    """Which of these stream queries belong to the query set in `setting` (bool mask)."""
    check_query_set(query_set)
    if query_set == "dataset" or not len(starts):
        return np.ones(len(starts), dtype=bool)
    return endpoints_clear(env, setting, starts, goals, env.robot.inference_cutoff)


def select(env, setting: str, count: int, query_set: str = "reference",
           kind: str = "eval") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stream indices, starts and goals of the first `count` queries of the set in `setting`."""
    check_query_set(query_set)
    n = max(count, 120)
    while True:
        starts, goals = load(env, kind, n)
        idx = np.flatnonzero(in_set(env, setting, starts, goals, query_set))[:count]
        if len(idx) == count:
            return idx, starts[idx], goals[idx]
        if n >= MAX_STREAM:
            raise UserError(f"only {len(idx)} of the first {n} {env.name} queries are in the '{query_set}' set "
                            f"({setting}); ask for fewer")
        n = min(2 * n, MAX_STREAM)


def set_indices(env, setting: str, stream_length: int, query_set: str = "reference",
                kind: str = "eval") -> np.ndarray:
    """Stream indices below `stream_length` that belong to the query set in `setting`."""
    starts, goals = load(env, kind, stream_length)
    return np.flatnonzero(in_set(env, setting, starts, goals, query_set))
