"""`fsdbench eval`: every (env, method, setting, N) over the fixed query set, into the results store."""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fsdbench.errors import UserError


@dataclass
class EvalSpec:
    envs: list[str]
    methods: list[str]
    settings: list[str]
    Ns: list[int]
    queries: int = 120
    samples: int = 100
    seed: int = 0
    shard: tuple[int, int] = (1, 1)
    profile: str = "cpu"
    checker: str = "exact"
    #: skip the (method, N) cells the paper's tables mark "--" (e.g. MPD-Retrain at N=64)
    paper_cells_only: bool = False
    #: which queries of the stream: `reference` (the reference's inference cutoff) or `dataset` (all)
    query_set: str = "reference"
    #: which stream: `eval` (the tables' queries) or `val` (the validation queries, for tuning)
    stream: str = "eval"
    #: method -> planner options (JSON-able) beyond its defaults (`fsdbench tune --guidance`)
    planner_options: dict = field(default_factory=dict)
    #: a per-query CSV (results/per_query.csv) whose rows of the same model, settings, samples, seed
    #: and checker are copied into the store instead of evaluated again (extending a released cell)
    reuse: str | None = None


def parse_methods(spec: str) -> list[str]:
    """`all` (Table I's planners: the paper's and the extensions), `ablation` (Table II's) or a
    comma-separated list of method specs (`fsdmp`, `fsdmp@width128`)."""
    from fsdbench.evaluation.tables import ABL_METHODS, method_block
    from fsdbench.registry import get_method_class, planner_names

    if spec == "all":
        return [m for m in planner_names() if method_block(m) in ("paper", "extension", "classical")]
    if spec == "ablation":
        return [m for m in planner_names() if m in ABL_METHODS]
    names = [m.strip() for m in spec.split(",") if m.strip()]
    for m in names:
        get_method_class(m)
    return names


#: queries per Ray task: small enough that the progress bars move and a lost worker costs little,
#: large enough that a task's start (a model load) stays a small share of it
QUERIES_PER_TASK = 5


@dataclass(frozen=True)
class EvalUnit:
    """A cell's queries that one task evaluates, with what the driver saw of the cell's model (the
    task refuses to write rows of another model)."""

    env: str
    method: str
    setting: str
    N: int
    queries: tuple[int, ...]
    checkpoint_id: str | None
    settings_id: str


def run(spec: EvalSpec, store, console=None, progress: bool = True, executor=None) -> dict:
    """Evaluate; returns counts of rows written / skipped and the notes (skips, missing models).

    `executor` (`fsdbench.executors`): None or local evaluates every cell here, a row at a time;
    ray evaluates each cell's missing queries as tasks of `QUERIES_PER_TASK` queries. The driver
    writes every row, so the store's rows are the same either way."""
    from fsdbench.evaluation.store import row_matches
    from fsdbench.evaluation.tables import NOT_APPLICABLE
    from fsdbench.learned import print_model_origin
    from fsdbench.registry import get_env
    from fsdbench.runtime import progress_bar, torch_setup

    torch_setup()
    _CACHE.clear()  # planners and query sets of this run only (a model may have changed since)
    store.claim_stream(spec.stream)
    notes, written, skipped, reused, origins = [], 0, 0, 0, set()
    reusable = _reusable_rows(spec.reuse)
    remote = executor is not None and executor.name != "local"
    units = []
    i_shard, n_shard = spec.shard
    with progress_bar(console, progress, "valid {task.fields[valid]}", every_unit=True) as bar:
        tasks = {}  # cell -> (its progress task, the valid rates written, its pending marker, queries to write)

        def record(unit: EvalUnit, rows: list[dict]) -> None:
            nonlocal written
            task, vals, marker, total = tasks[unit.env, unit.method, unit.setting, unit.N]
            for row in rows:
                store.write(row)
                written += 1
                vals.append(row["valid"])
                bar.update(task, advance=1, valid=f"{np.mean(vals):.1%}")
            if len(vals) == total:
                store.end_cell(marker)

        for env_name in spec.envs:
            get_env(env_name)
            for method in spec.methods:
                planner = _planner(method, env_name, spec.seed, spec.planner_options.get(method))
                for setting in spec.settings:
                    index = _query_set(spec, env_name, setting)[0]
                    mine = [int(q) for k, q in enumerate(index) if k % n_shard == i_shard - 1]
                    for N in spec.Ns:
                        label = f"{env_name} {method} {setting} N={N}"
                        if not planner.supports(N):
                            notes.append(f"{label}: skipped ({method} does not support N={N}; table shows --)")
                            continue
                        if spec.paper_cells_only and (method, N) in NOT_APPLICABLE:
                            notes.append(f"{label}: skipped (the paper's table has no such cell)")
                            continue
                        try:
                            planner.check_N(N)  # per-N planners (mpd-retrain) select their model here
                            if getattr(planner, "learned", False):
                                planner.load()
                                if planner.model_origin not in origins:
                                    origins.add(planner.model_origin)
                                    print_model_origin(console, planner)
                        except UserError as exc:
                            notes.append(f"{label}: {exc}")
                            continue
                        ckpt = _checkpoint_info(planner).get("checkpoint_id")
                        settings_id = planner.settings_id(setting == "extra")
                        same = dict(checkpoint=ckpt, settings=settings_id, stream=spec.stream, samples=spec.samples,
                                    seed=spec.seed, checker=spec.checker)
                        todo = [q for q in mine if not store.has(env_name, setting, method, N, q, **same)]
                        skipped += len(mine) - len(todo)
                        for q in list(todo):
                            row = reusable.get((env_name, setting, method, N, q))
                            if row is not None and row_matches(row, **same):
                                store.write(row)
                                todo.remove(q)
                                reused += 1
                        if not todo:
                            continue
                        tasks[env_name, method, setting, N] = (
                            bar.add_task(label, total=len(todo), valid="-"), [],
                            store.begin_cell(env_name, setting, method, N, todo), len(todo))
                        if remote:
                            units += [EvalUnit(env_name, method, setting, N, tuple(todo[i:i + QUERIES_PER_TASK]),
                                               ckpt, settings_id) for i in range(0, len(todo), QUERIES_PER_TASK)]
                        else:
                            unit = EvalUnit(env_name, method, setting, N, tuple(todo), ckpt, settings_id)
                            evaluate(spec, unit, on_row=lambda row, unit=unit: record(unit, [row]))
        if remote:
            context = worker_context()
            for unit, rows in executor.map_unordered(_RemoteEvaluate(spec, context), units):
                record(unit, rows)
    for cell in sorted(store.unchecked_settings):
        notes.append(f"{cell}: rows kept from before planner settings were recorded (not checked against "
                     f"the current settings); delete {store.root / cell} to redo them")
    return {"written": written, "skipped": skipped, "reused": reused, "notes": notes}


def _reusable_rows(path: str | None) -> dict[tuple, dict]:
    """The rows of a per-query CSV by (env, setting, method, N, query), empty cells as None."""
    if path is None:
        return {}
    import pandas as pd

    from fsdbench.evaluation.store import ResultStore

    valid = "valid: a per-query CSV that `fsdbench merge` wrote, such as results/per_query.csv"
    if not Path(path).is_file():
        raise UserError(f"--reuse {path}: no such file; {valid}")
    try:
        table = pd.read_csv(path, dtype={"checkpoint_id": str, "settings_id": str})
    except (OSError, ValueError) as exc:
        raise UserError(f"--reuse {path}: not a per-query CSV ({str(exc).splitlines()[0]}); {valid}") from None
    missing = [c for c in (*ResultStore.ROW_KEY, "checkpoint_id", "samples") if c not in table.columns]
    if missing:
        raise UserError(f"--reuse {path}: not a per-query CSV (no column {', '.join(missing)}); {valid}")
    out = {}
    for row in table.to_dict("records"):
        row = {k: (None if pd.isna(v) else v) for k, v in row.items()}
        out[row["env"], row["setting"], row["method"], int(row["N"]), int(row["query"])] = row
    return out


# ---- one unit's evaluation (here, or in a Ray worker) -----------------------------------------
# A worker process keeps its planners, checkers and query sets between the units it runs.
_CACHE: dict = {}


def _cached(key: tuple, make):
    if key not in _CACHE:
        _CACHE[key] = make()
    return _CACHE[key]


def _planner(method: str, env_name: str, seed: int, options: dict | None = None):
    import json

    from fsdbench.registry import get_env, make_planner

    options = options or {}
    return _cached(("planner", method, env_name, seed, json.dumps(options, sort_keys=True)),
                   lambda: make_planner(method, get_env(env_name), seed=seed, **options))


def _query_set(spec: EvalSpec, env_name: str, setting: str):
    """(stream indices, starts, goals) of a setting's filtered query set; rows name a query by its
    stream index."""
    from fsdbench.evaluation import queries as qmod
    from fsdbench.registry import get_env

    return _cached(("queries", env_name, setting, spec.queries, spec.query_set, spec.stream),
                   lambda: qmod.select(get_env(env_name), setting, spec.queries, spec.query_set, kind=spec.stream))


def _checker(env_name: str, setting: str, checker: str):
    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.registry import get_env

    return _cached(("checker", env_name, setting, checker),
                   lambda: ValidityChecker(get_env(env_name), setting, checker=checker))


def _checkpoint_info(planner) -> dict:
    return (getattr(planner, "checkpoint_info", {}) if getattr(planner, "learned", False) else {}) or {}


def evaluate(spec: EvalSpec, unit: EvalUnit, on_row=None) -> list[dict]:
    """The rows of `unit`'s queries (`on_row` called with each as it is finished)."""
    from fsdbench.evaluation.metrics import query_metrics
    from fsdbench.planner import Problem
    from fsdbench.registry import get_env
    from fsdbench.runtime import git_commit

    env = get_env(unit.env)
    planner = _planner(unit.method, unit.env, spec.seed, spec.planner_options.get(unit.method))
    planner.check_N(unit.N)
    info = _checkpoint_info(planner)
    if info.get("checkpoint_id") != unit.checkpoint_id:
        raise UserError(f"{unit.env} {unit.method} N={unit.N}: this worker's model is "
                        f"{info.get('checkpoint_id')}, the driver's {unit.checkpoint_id} (a changed or "
                        f"unshared work directory)")
    index, set_starts, set_goals = _query_set(spec, unit.env, unit.setting)
    where = {int(q): k for k, q in enumerate(index.tolist())}
    checker = _checker(unit.env, unit.setting, spec.checker)
    commit, host = git_commit(), platform.node()
    guide = unit.setting == "extra"
    rows = []
    for q in unit.queries:
        problem = Problem(env, unit.setting, set_starts[where[q]], set_goals[where[q]])
        t0 = time.perf_counter()
        trajs = planner.plan(problem, spec.samples, unit.N, guide=guide)
        plan_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        # exhaustive: the collision intensity counts every colliding configuration
        res = checker.check(trajs, exhaustive=True)
        check_s = time.perf_counter() - t1
        row = {"env": unit.env, "setting": unit.setting, "method": unit.method, "N": unit.N, "query": q,
               **query_metrics(np.asarray(trajs, dtype=np.float64), res),
               "guided": guide, "plan_seconds": plan_s, "check_seconds": check_s,
               "checker": spec.checker, "seed": spec.seed, "profile": spec.profile,
               "commit": commit, "host": host, "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
               "checkpoint_step": info.get("step"), "checkpoint_id": unit.checkpoint_id,
               "settings_id": unit.settings_id, "stream": spec.stream,
               "dataset_id": info.get("dataset_id")}
        rows.append(row)
        if on_row is not None:
            on_row(row)
    return rows


def worker_context() -> dict:
    """What a worker process needs of the driver's set-up: the work directory (absolute), the
    shipped models' home and the device."""
    import os

    from fsdbench.device import current
    from fsdbench.runtime import workdir

    return {"FSDBENCH_HOME": str(Path(workdir()).resolve()),
            "FSDBENCH_MODELS": os.environ.get("FSDBENCH_MODELS"),
            "FSDBENCH_MODEL_SOURCE": os.environ.get("FSDBENCH_MODEL_SOURCE"),
            "device": str(current())}


class _RemoteEvaluate:
    """`evaluate` as a picklable callable for the executor's workers (one thread each)."""

    def __init__(self, spec: EvalSpec, context: dict):
        self.spec, self.context = spec, context

    def __call__(self, unit: EvalUnit) -> list[dict]:
        import os

        from fsdbench import device
        from fsdbench.runtime import torch_setup

        for key, value in self.context.items():
            if key.startswith("FSDBENCH_") and value is not None:
                os.environ[key] = value
        torch_setup().set_num_threads(1)
        device.use(self.context["device"])
        return evaluate(self.spec, unit)
