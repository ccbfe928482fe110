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


def _coerce(text: str, default):
    """`text` as the type of a field's default value (bool, int, float, str or a tuple of floats)."""
    if isinstance(default, bool):
        if text.lower() in ("true", "1", "yes", "on"):
            return True
        if text.lower() in ("false", "0", "no", "off"):
            return False
        raise ValueError("expected true or false")
    if isinstance(default, tuple):
        return tuple(float(v) for v in text.split(",") if v.strip())
    return type(default)(text)


def parse_settings(pairs: list[str], *config_classes: type, exclude: tuple[str, ...] = ()) -> list[dict]:
    """`["alpha=0.75", "weight_decay=0.1"]` → one override dict per config class, each value
    converted to the type of the field it sets. An unknown key, one in `exclude` (set by its own
    option) or a bad value is a UserError."""
    defaults = [{f.name: getattr(cls(), f.name) for f in fields(cls) if f.name not in exclude}
                for cls in config_classes]
    out: list[dict] = [{} for _ in config_classes]
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip()
        where = next((i for i, d in enumerate(defaults) if key in d), None)
        if not sep or where is None:
            valid = sorted(k for d in defaults for k in d)
            raise UserError(f"--set wants KEY=VALUE with KEY one of: {', '.join(valid)} (got '{pair}')")
        try:
            out[where][key] = _coerce(text.strip(), defaults[where][key])
        except ValueError as exc:
            raise UserError(f"--set {key}: cannot read '{text}' ({exc})") from None
    return out


#: settings of how a run executes, not of what it trains (torch.compile or eager): they name no probe
RUNTIME_SETTINGS = ("compile",)


def settings_tag(pairs: list[str]) -> str:
    """A model-directory suffix naming the settings, e.g. `set-alpha0.75-weight_decay0.1`."""
    pairs = [p for p in pairs if p.partition("=")[0].strip() not in RUNTIME_SETTINGS]
    parts = [p.replace("=", "").replace(",", "_").replace("/", "_").replace(" ", "") for p in sorted(pairs)]
    return "set-" + "-".join(parts) if parts else ""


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
    # Cutoff c of start/goal sampling, RRTConnect and the GPMP hinge; None = the robot's (the
    # reference's 0.02 point mass / 0.05 Panda). Larger c gives the learner slack against its
    # own low-noise error (docs/decisions.md: expert-datasets).
    clearance: float | None = None
    # Cutoff of the GPMP hinge alone; None = `clearance`. Start/goal and RRT keep the cutoff above,
    # so the contexts stay those of the evaluation queries (which may start close to an obstacle)
    # while the soft hinge still pushes paths out wherever the free space allows.
    gpmp_clearance: float | None = None
    # OMPL's shortcutting (reduceVertices, partialShortcutPath) of each RRTConnect path before GPMP,
    # as the MPD-Splines data pipeline does (mpd-splines-reference §4; docs/decisions.md:
    # expert-datasets). Off: MPD's pipeline, which has no shortcutting.
    rrt_simplify: bool = False
    # GPMP's GP smoothness prior (Q_c = sigma^2 I) and its stopping tolerance (relative error
    # decrease); None: the robot's (`GPMPConfig.for_robot`). A smaller sigma gives smoother paths;
    # tolerance 0 runs all `gpmp_max_iters` iterations, as the reference's fixed 500 steps.
    gpmp_sigma_gp: float | None = None
    gpmp_relative_tol: float | None = None

    @classmethod
    def for_env(cls, profile: str, robot_name: str, **overrides) -> DatasetConfig:
        check_profile(profile)
        panda = robot_name == "panda"
        base = {
            "smoke": dict(contexts=3, per_context=4, rrt_time_limit=2.0, gpmp_max_iters=30),
            "cpu": dict(contexts=200 if panda else 500, per_context=20),
            # the reference refines with 500 GPMP2 iterations, one at a time, no stopping rule
            # (mpd-reference §2.2); the cpu profile stops at the tolerance (docs/experiments.md)
            "paper": dict(contexts=500, per_context=20, rrt_time_limit=30.0, gpmp_max_iters=500,
                          gpmp_relative_tol=0.0),
        }[profile]
        base["rrt_range"] = 0.3 if not panda else 0.7854  # MPD RRTConnect n_radius (mpd-reference §7.1)
        cfg = cls(profile=profile, **base)
        overrides = {k: v for k, v in overrides.items() if v is not None}
        if "contexts" in overrides and overrides["contexts"] < 1:
            raise UserError("--contexts must be at least 1")
        if "per_context" in overrides and overrides["per_context"] < 1:
            raise UserError("--per-context must be at least 1")
        for key, flag in (("gpmp_max_iters", "--gpmp-iters"), ("gpmp_sigma_gp", "--gpmp-sigma-gp")):
            if key in overrides and not overrides[key] > 0:
                raise UserError(f"{flag} must be positive, got {overrides[key]}")
        if "gpmp_relative_tol" in overrides and not 0.0 <= overrides["gpmp_relative_tol"] < 1.0:
            raise UserError(f"--gpmp-tol must lie in [0, 1), got {overrides['gpmp_relative_tol']}")
        for key in ("clearance", "gpmp_clearance"):
            if key in overrides and not 0.0 <= overrides[key] <= 0.2:
                raise UserError(f"--{key.replace('_', '-')} must lie in [0, 0.2] (a margin beyond the robot's "
                                f"collision radius), got {overrides[key]}")
        return apply_overrides(cfg, **overrides)
