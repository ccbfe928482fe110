"""`fsdbench tune`: the equal-tuning protocol of the fair comparison.

Every learned planner declares a small grid (`LearnedPlanner.tuning_grid`: `--set` keys and their
values, at most `MAX_SETTINGS` combinations). Each combination trains a probe model at one budget
(`--steps` or `--budget-tflop`, the same for every planner of an environment), and is scored by the
prior-only valid rate at N=64 on the fixed validation queries (the `val` stream; never the
evaluation queries). `tune_guidance` (`fsdbench tune --guidance`) scores a guided planner's
guidance grid (`LearnedPlanner.guidance_grid`) with its trained model by the same rule. The grids
and the protocol are docs/decisions.md: tuning-protocol.
"""

from __future__ import annotations

import itertools
from pathlib import Path

from fsdbench.errors import UserError

#: the most settings a planner's grid may hold (the same tuning effort for every planner)
MAX_SETTINGS = 6
TUNE_N = 64


def grid_settings(grid: dict[str, tuple]) -> list[list[str]]:
    """Every combination of a grid as `--set` pairs, keys in sorted order:
    {"lr": (1e-3,), "width": (64, 128)} → [["lr=0.001", "width=64"], ["lr=0.001", "width=128"]]."""
    keys = sorted(grid)
    return [[f"{k}={v}" for k, v in zip(keys, combo, strict=True)]
            for combo in itertools.product(*(grid[k] for k in keys))]


def planner_grid(cls) -> list[list[str]]:
    """The planner's tuning settings; a UserError for a planner without a grid."""
    from fsdbench.registry import get_planner_class, planner_names

    grid = getattr(cls, "tuning_grid", None)
    if not grid:
        takers = [n for n in planner_names() if getattr(get_planner_class(n), "tuning_grid", None)
                  and not getattr(get_planner_class(n), "model_of", None)]
        raise UserError(f"planner '{cls.name}' has no tuning grid; planners that do: {', '.join(takers)}")
    settings = grid_settings(grid)
    if len(settings) > MAX_SETTINGS:  # a plugin's mistake, not the user's
        raise ValueError(f"{cls.name}.tuning_grid has {len(settings)} settings; at most {MAX_SETTINGS}")
    return settings


def budget_label(steps: int | None, budget_tflop: float | None) -> str:
    if (steps is None) == (budget_tflop is None):
        why = "the environment declares none for this profile" if steps is None else "not both"
        raise UserError(f"tune needs one budget for every setting: give --steps S or --budget-tflop B ({why})")
    if (steps is not None and steps < 1) or (budget_tflop is not None and budget_tflop <= 0):
        raise UserError("--steps and --budget-tflop must be positive")
    return f"{steps}steps" if steps is not None else f"{budget_tflop:g}tflop"


def probe_tag(pairs: list[str], budget: str) -> str:
    """The model tag of one grid setting at one budget: `tune-<budget>-<settings>`."""
    from fsdbench.config import settings_tag

    return f"tune-{budget}-{settings_tag(pairs).removeprefix('set-')}"


def tune(method: str, env_name: str, profile: str = "cpu", steps: int | None = None,
         budget_tflop: float | None = None, queries: int = 20, samples: int = 20, console=None,
         progress: bool = True) -> Path:
    """Train and score every setting of the planner's grid (each resumes where it stopped, and
    finished evaluations are reused); writes <workdir>/tuning/<method>-<env>-<budget>.csv, one row
    per setting (its score, whether it is the current setting, its validation loss), and returns
    its path. The chosen setting is `best_setting`'s."""
    import pandas as pd

    from fsdbench.config import parse_settings
    from fsdbench.diffusion.training import TrainConfig
    from fsdbench.evaluation import queries as qmod
    from fsdbench.evaluation.runner import EvalSpec, run
    from fsdbench.evaluation.store import ResultStore
    from fsdbench.registry import get_env, get_planner_class, make_planner
    from fsdbench.runtime import workdir

    cls = get_planner_class(method)
    if not getattr(cls, "learned", False) or getattr(cls, "model_of", None):
        raise UserError(f"planner '{method}' trains no model of its own: nothing to tune")
    settings = planner_grid(cls)
    env = get_env(env_name)
    if steps is None and budget_tflop is None:  # the environment's budget (matched-budgets)
        budget_tflop = env.train_budget_tflop.get(profile)
    budget = budget_label(steps, budget_tflop)
    if queries < 1 or samples < 1:
        raise UserError("--queries and --samples must be at least 1")
    store = ResultStore(workdir() / "store-val")
    index = set(qmod.select(env, "train", queries, kind="val")[0].tolist())
    current = cls.current_setting(env_name, profile)
    cells = []
    for i, pairs in enumerate(settings, 1):
        model_over, train_over = parse_settings(pairs, cls.settable_config, TrainConfig)
        is_current = {**model_over, **train_over} == current
        if budget_tflop is not None:
            train_over["budget_tflop"] = budget_tflop
        tag = probe_tag(pairs, budget)
        if console:
            console.print(f"[bold]setting {i}/{len(settings)}[/]: {' '.join(pairs)} ({budget}) -> {method}@{tag}")
        cls.train(env_name, profile=profile, steps=steps, console=console, progress=progress,
                  train_overrides=train_over, tag=tag, **model_over)
        spec = EvalSpec([env_name], [f"{method}@{tag}"], ["train"], [TUNE_N], queries, samples, profile=profile,
                        stream="val")
        run(spec, store, console=console, progress=progress)
        cells.append((pairs, tag, is_current, make_planner(f"{method}@{tag}", env).checkpoint_info))
    stored = store.rows()
    stored = stored[(stored.env == env_name) & (stored.setting == "train") & (stored.N == TUNE_N)
                    & stored["query"].isin(index)]
    rows = []
    for pairs, tag, is_current, info in cells:
        got = stored[(stored.method == f"{method}@{tag}") & (stored.checkpoint_id == info["checkpoint_id"])]
        rows.append({"method": method, "env": env_name, "setting": " ".join(pairs), "tag": tag, "budget": budget,
                     "current": is_current,
                     "steps": info["step"], "train_tflop": (info["train_flops"] or 0) / 1e12,
                     "train_minutes": (info["train_seconds"] or 0) / 60,
                     "valid": got["valid"].mean(), "success": got["success"].mean(),
                     "queries": len(got), "samples": samples, "val_loss": info["val_loss"],
                     "checkpoint_id": info["checkpoint_id"]})
    return _write_scores(pd.DataFrame(rows), f"{method}-{env_name}-{budget}.csv", print_tuning, console)


def best_setting(table) -> int:
    """The index of the chosen row: the highest valid rate; a tie goes to the current setting when
    it is among the tied (a grid that cannot tell its settings apart changes nothing), else to the
    first tied row in the grid's order (docs/decisions.md: tuning-protocol). Rates equal to 1e-9
    are tied: a mean of per-query fractions depends on the order of its terms in the last bits."""
    valid = table["valid"].round(9)
    top = table[valid == valid.max()]
    current = top[top["current"].astype(bool)]
    return int((current if len(current) else top).index[0])


def guidance_label(values: dict) -> str:
    """`{"weight": 0.6667, "extra_steps": 160}` -> "weight=0.6667 extra_steps=160"."""
    return " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items())


def tune_guidance(method: str, env_name: str, profile: str = "cpu", queries: int = 20, samples: int = 20,
                  console=None, progress: bool = True) -> Path:
    """Score every setting of the planner's guidance grid (`LearnedPlanner.guidance_grid`) with its
    model as it is: guided valid rate at N=64 in the extra setting on the first validation queries.
    Each setting keeps its own store under <workdir>/tuning/guidance/ (re-running resumes); writes
    <workdir>/tuning/<method>-<env>-guidance.csv and returns its path."""
    import pandas as pd

    from fsdbench.evaluation.runner import EvalSpec, run
    from fsdbench.evaluation.store import ResultStore
    from fsdbench.registry import get_env, get_planner_class, make_planner
    from fsdbench.runtime import workdir

    cls = get_planner_class(method)
    env = get_env(env_name)
    seed = 0  # the evaluation's planner seed (EvalSpec), so the rows' settings ids are these planners'
    base = make_planner(method, env, seed=seed)
    grid = base.guidance_grid() if getattr(cls, "learned", False) else []
    if not grid:
        from fsdbench.registry import planner_names

        takers = [n for n in planner_names() if getattr(get_planner_class(n), "guidance_keys", None)]
        raise UserError(f"planner '{method}' has no guidance grid; planners that do: {', '.join(takers)}")
    if queries < 1 or samples < 1:
        raise UserError("--queries and --samples must be at least 1")
    N = TUNE_N if base.supports(TUNE_N) else base.supported_N[0]
    now = base.guide_values()
    rows = []
    for i, values in enumerate(grid, 1):
        options = {k: v for k, v in base.guide_options(values).items() if k != "seed"}
        planner = make_planner(method, env, seed=seed, **options)
        label = guidance_label(values)
        if console:
            console.print(f"[bold]guidance {i}/{len(grid)}[/]: {label}")
        store = ResultStore(workdir() / "tuning" / "guidance" / f"{method}-{env_name}" / planner.settings_id(True))
        spec = EvalSpec([env_name], [method], ["extra"], [N], queries, samples, seed, profile=profile, stream="val",
                        planner_options={method: options})
        run(spec, store, console=console, progress=progress)
        got = store.rows()
        info = planner.checkpoint_info
        got = got[got.checkpoint_id == info["checkpoint_id"]]
        rows.append({"method": method, "env": env_name, "setting": label, "N": N,
                     "current": all(now[k] == v for k, v in values.items()),
                     "valid": got["valid"].mean(), "success": got["success"].mean(), "queries": len(got),
                     "samples": samples, "checkpoint_id": info["checkpoint_id"],
                     "settings_id": planner.settings_id(True)})
    return _write_scores(pd.DataFrame(rows), f"{method}-{env_name}-guidance.csv", print_guidance_tuning, console)


def _write_scores(table, name: str, show, console) -> Path:
    """Write a grid's scores to <workdir>/tuning/NAME and print them with `show`."""
    from fsdbench.runtime import workdir

    out = workdir() / "tuning" / name
    out.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(out, index=False)
    if console:
        show(table, console)
        console.print(f"wrote {out}")
    return out


def print_guidance_tuning(table, console) -> None:
    """The guidance grid's scores, best first; the best and the current setting marked."""
    from rich.table import Table

    t = Table(title=f"guidance of {table.method.iloc[0]} on {table.env.iloc[0]} (valid at N={table.N.iloc[0]}, "
                    "guided, extra obstacles, validation queries)")
    for col in ("setting", "valid %", "success %", "queries × samples", ""):
        t.add_column(col)
    best = best_setting(table)
    for i, r in table.sort_values("valid", ascending=False).iterrows():
        mark = ", ".join(m for m, on in (("best", i == best), ("current", bool(r.current))) if on)
        t.add_row(r.setting, f"{100 * r.valid:.1f}", f"{100 * r.success:.0f}", f"{r.queries} × {r.samples}", mark)
    console.print(t)


def print_tuning(table, console) -> None:
    """The grid's scores, best first; the best and the current setting marked."""
    from pandas import isna
    from rich.table import Table

    t = Table(title=f"tuning {table.method.iloc[0]} on {table.env.iloc[0]} ({table.budget.iloc[0]}; valid at "
                    f"N={TUNE_N}, prior only, validation queries)")
    for col in ("setting", "valid %", "success %", "queries × samples", "steps", "TFLOP", "minutes", "val loss", ""):
        t.add_column(col)
    best = best_setting(table)
    for i, r in table.sort_values("valid", ascending=False).iterrows():
        mark = ", ".join(m for m, on in (("best", i == best), ("current", bool(r.current))) if on)
        loss = "-" if isna(r.val_loss) else f"{r.val_loss:.4f}"
        t.add_row(r.setting, f"{100 * r.valid:.1f}", f"{100 * r.success:.0f}", f"{r.queries} × {r.samples}",
                  f"{r.steps:,}", f"{r.train_tflop:.2f}", f"{r.train_minutes:.1f}", loss, mark)
    console.print(t)
