"""Plugin registries for environments and planners, discovered through entry points.

Groups `fsdbench.envs` (a callable returning an Environment) and `fsdbench.planners` (a Planner
class). The core never imports a plugin by name: a third-party package adds one by declaring an
entry point in its own metadata.
"""

from __future__ import annotations

from functools import cache
from importlib.metadata import entry_points

from fsdbench.errors import UserError

ENV_GROUP = "fsdbench.envs"
PLANNER_GROUP = "fsdbench.planners"


def _entry_points(group: str) -> dict:
    return {ep.name: ep for ep in entry_points(group=group)}


def env_names() -> list[str]:
    return sorted(_entry_points(ENV_GROUP))


def planner_names() -> list[str]:
    return sorted(_entry_points(PLANNER_GROUP))


@cache
def get_env(name: str):
    eps = _entry_points(ENV_GROUP)
    if name not in eps:
        raise UserError(f"unknown environment '{name}'; valid: {', '.join(sorted(eps)) or '(none installed)'}")
    return _load(eps[name])()


def _load(ep):
    try:
        return ep.load()
    except Exception as exc:  # a broken third-party plugin must not crash the CLI with a traceback
        raise UserError(f"plugin '{ep.name}' ({ep.value}) failed to load: {type(exc).__name__}: {exc}") from None


def get_planner_class(name: str):
    eps = _entry_points(PLANNER_GROUP)
    if name not in eps:
        raise UserError(f"unknown planner '{name}'; valid: {', '.join(sorted(eps)) or '(none installed)'}")
    return _load(eps[name])


MODEL_TAG_SEP = "@"


def split_method(spec: str) -> tuple[str, str]:
    """`fsdmp@set-width128` -> ("fsdmp", "set-width128"): a planner and the tag of one of its probe
    models (`models/<planner>/<env>-<tag>`, the directory `fsdbench train --set` writes); no tag: ""."""
    name, _, tag = spec.partition(MODEL_TAG_SEP)
    return name.strip(), tag.strip()


def get_method_class(spec: str):
    """The planner class of a method spec (`name` or `name@tag`); a tag on a planner that takes none
    is a UserError."""
    name, tag = split_method(spec)
    cls = get_planner_class(name)
    if tag and not getattr(cls, "takes_model_tag", False):
        takers = [n for n in planner_names() if getattr(get_planner_class(n), "takes_model_tag", False)]
        raise UserError(f"'{spec}': planner '{name}' has no probe models to select with '@'; "
                        f"planners that do: {', '.join(takers)}")
    return cls


def make_planner(spec: str, env, **options):
    """A planner for `env` from a method spec: `fsdmp` (its default model) or `fsdmp@<tag>` (the probe
    model that `fsdbench train fsdmp --set ...` wrote under the tag)."""
    tag = split_method(spec)[1]
    return get_method_class(spec)(env, **({"model_tag": tag} if tag else {}), **options)


def parse_env_list(spec: str) -> list[str]:
    """'all' or a comma-separated list of environment names, validated."""
    names = env_names() if spec == "all" else [s.strip() for s in spec.split(",") if s.strip()]
    for n in names:
        get_env(n)
    return names
