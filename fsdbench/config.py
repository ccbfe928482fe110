"""Typed configurations with named profiles (`smoke`, `cpu`, `paper`).

Each config is a dataclass; a profile is a set of field values; `--flag` overrides apply last.
Configs are saved (as dicts) inside every dataset and checkpoint.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

from fsdbench.errors import UserError

PROFILES = ("smoke", "cpu", "paper")


def check_profile(profile: str) -> str:
    if profile not in PROFILES:
        raise UserError(f"unknown profile '{profile}'; valid: {', '.join(PROFILES)}")
    return profile


def apply_overrides(cfg, **overrides):
    """Replace fields whose override is not None; reject unknown fields."""
    names = {f.name for f in fields(cfg)}
    clean = {}
    for k, v in overrides.items():
        if v is None:
            continue
        if k not in names:
            raise UserError(f"unknown setting '{k}' for {type(cfg).__name__}")
        clean[k] = v
    return replace(cfg, **clean)


def to_dict(cfg) -> dict:
    return asdict(cfg)


@dataclass(frozen=True)
class DatasetConfig:
    """Expert dataset: per context (start-goal pair) `per_context` RRTConnect runs refined by GPMP."""

    profile: str = "cpu"
    contexts: int = 500
    per_context: int = 20
    seed: int = 0
    n_support: int = 64
    rrt_time_limit: float = 10.0  # seconds per RRTConnect run (safety cap)
    rrt_max_iterations: int = 20_000  # deterministic termination (iterations of the planner loop)
    rrt_range: float = 0.0  # 0 = OMPL default (a fraction of the space extent)
    start_goal_tries: int = 1000
    gpmp_max_iters: int = 100

    @classmethod
    def for_env(cls, profile: str, robot_name: str, **overrides) -> DatasetConfig:
        check_profile(profile)
        panda = robot_name == "panda"
        base = {
            "smoke": dict(contexts=3, per_context=4, rrt_time_limit=2.0, gpmp_max_iters=30),
            "cpu": dict(contexts=200 if panda else 500, per_context=20),
            "paper": dict(contexts=500, per_context=20, rrt_time_limit=30.0),
        }[profile]
        base["rrt_range"] = 0.3 if not panda else 0.7854  # MPD RRTConnect n_radius (mpd-reference §7.1)
        cfg = cls(profile=profile, **base)
        overrides = {k: v for k, v in overrides.items() if v is not None}
        if "contexts" in overrides and overrides["contexts"] < 1:
            raise UserError("--contexts must be at least 1")
        if "per_context" in overrides and overrides["per_context"] < 1:
            raise UserError("--per-context must be at least 1")
        return apply_overrides(cfg, **overrides)
