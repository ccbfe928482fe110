"""`fsdbench eval`: every (env, method, setting, N) over the fixed query set, into the results store."""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass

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


def run(spec: EvalSpec, store, console=None, progress: bool = True) -> dict:
    """Evaluate; returns counts of rows written / skipped and the notes (skips, missing models)."""
    from fsdbench.evaluation import queries as qmod
    from fsdbench.evaluation.metrics import query_metrics
    from fsdbench.evaluation.tables import NOT_APPLICABLE
    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.learned import print_model_origin
    from fsdbench.planner import Problem
    from fsdbench.registry import get_env, make_planner
    from fsdbench.runtime import git_commit, progress_bar, torch_setup

    torch_setup()
    store.claim_stream(spec.stream)
    notes, written, skipped, origins = [], 0, 0, set()
    i_shard, n_shard = spec.shard
    commit, host = git_commit(), platform.node()
    with progress_bar(console, progress, "valid {task.fields[valid]}", every_unit=True) as bar:
        for env_name in spec.envs:
            env = get_env(env_name)
            # the rows name a query by its stream index; each setting has its own filtered set
            query_sets = {setting: qmod.select(env, setting, spec.queries, spec.query_set, kind=spec.stream)
                          for setting in spec.settings}
            for method in spec.methods:
                planner = make_planner(method, env, seed=spec.seed)
                for setting in spec.settings:
                    index, set_starts, set_goals = query_sets[setting]
                    starts = dict(zip(index.tolist(), set_starts, strict=True))
                    goals = dict(zip(index.tolist(), set_goals, strict=True))
                    mine = [int(q) for k, q in enumerate(index) if k % n_shard == i_shard - 1]
                    checker = ValidityChecker(env, setting, checker=spec.checker)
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
                        info = getattr(planner, "checkpoint_info", {}) if getattr(planner, "learned", False) else {}
                        info = info or {}
                        ckpt = info.get("checkpoint_id")
                        settings_id = planner.settings_id(setting == "extra")
                        todo = [q for q in mine if not store.has(env_name, setting, method, N, q, checkpoint=ckpt,
                                                                 settings=settings_id, stream=spec.stream)]
                        skipped += len(mine) - len(todo)
                        if not todo:
                            continue
                        task = bar.add_task(label, total=len(todo), valid="-")
                        vals = []
                        for q in todo:
                            problem = Problem(env, setting, starts[q], goals[q])
                            guide = setting == "extra"
                            t0 = time.perf_counter()
                            trajs = planner.plan(problem, spec.samples, N, guide=guide)
                            plan_s = time.perf_counter() - t0
                            t1 = time.perf_counter()
                            # exhaustive: the collision intensity counts every colliding configuration
                            res = checker.check(trajs, exhaustive=True)
                            check_s = time.perf_counter() - t1
                            row = {"env": env_name, "setting": setting, "method": method, "N": N, "query": q,
                                   **query_metrics(np.asarray(trajs, dtype=np.float64), res),
                                   "guided": guide, "plan_seconds": plan_s, "check_seconds": check_s,
                                   "checker": spec.checker, "seed": spec.seed, "profile": spec.profile,
                                   "commit": commit, "host": host, "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                   "checkpoint_step": info.get("step"), "checkpoint_id": ckpt,
                                   "settings_id": settings_id, "stream": spec.stream,
                                   "dataset_id": info.get("dataset_id")}
                            store.write(row)
                            written += 1
                            vals.append(row["valid"])
                            bar.update(task, advance=1, valid=f"{np.mean(vals):.1%}")
    for cell in sorted(store.unchecked_settings):
        notes.append(f"{cell}: rows kept from before planner settings were recorded (not checked against "
                     f"the current settings); delete {store.root / cell} to redo them")
    return {"written": written, "skipped": skipped, "notes": notes}
