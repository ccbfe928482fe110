"""`fsdbench reproduce`: every stage (datasets, trainings, evaluations, tables, figures), resumable.

Each stage is skipped when its artifact is complete (datasets and checkpoints resume; evaluation
rows are skipped when present). Stage wall times are recorded in <out>/README.md.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path

from fsdbench.errors import UserError


@dataclass(frozen=True)
class ReproduceProfile:
    queries: int
    samples: int
    Ns: tuple[int, ...]
    ablation_Ns: tuple[int, ...]


PROFILES = {
    "smoke": ReproduceProfile(queries=3, samples=8, Ns=(64, 1024), ablation_Ns=(32, 64, 256)),
    "cpu": ReproduceProfile(queries=50, samples=100, Ns=(64, 1024), ablation_Ns=(32, 64, 256, 512, 1024)),
    "paper": ReproduceProfile(queries=120, samples=100, Ns=(64, 1024), ablation_Ns=(32, 64, 256, 512, 1024)),
}


def run(profile: str, envs: list[str], out: Path, console, methods: list[str] | None = None,
        workers: int = 1) -> None:
    from fsdbench.data import dataset as ds_mod
    from fsdbench.evaluation.runner import EvalSpec, parse_methods
    from fsdbench.evaluation.runner import run as run_eval
    from fsdbench.evaluation.store import ResultStore, record_last_store
    from fsdbench.evaluation.tables import ABL_ENVS, ABL_METHODS, QUERY_SET_NOTES, render, select_queries
    from fsdbench.registry import get_env, get_planner_class, planner_names
    from fsdbench.runtime import git_commit, workdir

    if profile not in PROFILES:
        raise UserError(f"unknown profile '{profile}'; valid: {', '.join(PROFILES)}")
    prof = PROFILES[profile]
    available = set(planner_names())
    table_methods = [m for m in (methods or parse_methods("all")) if m in available]
    out.mkdir(parents=True, exist_ok=True)
    store = ResultStore(out / "store")
    record_last_store(store.root, profile)
    stages: list[dict] = []

    def stage(name: str, fn, command: str):
        t0 = time.perf_counter()
        console.rule(f"[bold]{name}")
        fn()
        stages.append({"stage": name, "seconds": round(time.perf_counter() - t0, 1), "command": command})

    for env_name in envs:
        env = get_env(env_name)
        cfg = env.dataset_config(profile)
        stage(f"dataset {env_name}",
              lambda env_name=env_name, cfg=cfg: ds_mod.build(env_name, cfg, workers=workers, console=console),
              f"fsdbench dataset --env {env_name} --profile {profile} --workers {workers}")
        abl = [m for m in ABL_METHODS if m in available and m != "fsdmp"] if env_name in ABL_ENVS else []
        for m in [*table_methods, *abl]:
            cls = get_planner_class(m)
            if not getattr(cls, "learned", False):
                continue
            Ns = [1024] if m == "mpd-retrain" else [64]
            for n in Ns:
                stage(f"train {m} {env_name} N={n}",
                      lambda cls=cls, n=n, env_name=env_name: cls.train(env_name, profile=profile, N=n,
                                                                        console=console),
                      f"fsdbench train {m} --env {env_name} --profile {profile}" + (f" --N {n}" if n != 64 else ""))
        spec = EvalSpec([env_name], table_methods, ["train", "extra"], list(prof.Ns), prof.queries, prof.samples,
                        profile=profile, paper_cells_only=True)
        stage(f"eval {env_name}", lambda spec=spec: _eval(run_eval, spec, store, console),
              f"fsdbench eval --env {env_name} --methods {','.join(table_methods)} --N {' '.join(map(str, prof.Ns))}"
              f" --queries {prof.queries} --samples {prof.samples} --profile {profile} --store {out / 'store'}")
        if abl:
            spec = EvalSpec([env_name], ["fsdmp", *abl], ["train"], list(prof.ablation_Ns), prof.queries,
                            prof.samples, profile=profile)
            stage(f"ablation eval {env_name}", lambda spec=spec: _eval(run_eval, spec, store, console),
                  f"fsdbench eval --env {env_name} --methods ablation --setting train --N "
                  f"{' '.join(map(str, prof.ablation_Ns))} --queries {prof.queries} --samples {prof.samples} "
                  f"--store {out / 'store'}")
    store.consolidate(out / "per_query.csv")
    # a store kept from before the reference query set may hold other queries' rows too
    rows, note = select_queries(store.rows(), "reference"), QUERY_SET_NOTES["reference"]
    for which in ("benchmark", "ablation"):
        for fmt, ext in (("md", "md"), ("csv", "csv"), ("latex", "tex")):
            (out / f"table_{which}.{ext}").write_text(render(rows, which, fmt, note=note))
    console.print(render(rows, "benchmark", "md", note=note))
    _write_readme(out, profile, envs, stages, git_commit(), prof, workdir())


def _eval(run_eval, spec, store, console):
    res = run_eval(spec, store, console=console)
    for note in res["notes"]:
        console.print(f"[yellow]note:[/] {note}")


def _write_readme(out: Path, profile: str, envs, stages, commit, prof, wd) -> None:
    import os

    hw = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {platform.system()}"
    lines = [f"# Reproduction results ({profile} profile)", "",
             f"- commit: `{commit}`", f"- hardware: {hw} ({platform.node()})",
             f"- environments: {', '.join(envs)}",
             f"- evaluation: {prof.queries} queries x {prof.samples} samples, N = {list(prof.Ns)}; "
             f"ablation N = {list(prof.ablation_Ns)}",
             f"- date: {time.strftime('%Y-%m-%d %H:%M:%S')}", "", "| stage | wall time (s) | command |", "|---|---|---|"]
    lines += [f"| {s['stage']} | {s['seconds']} | `{s['command']}` |" for s in stages]
    lines += ["", "Regenerate everything: `fsdbench reproduce --profile " + profile + " --env " + ",".join(envs)
              + f" --out {out}` (stages already done are skipped).", ""]
    (out / "README.md").write_text("\n".join(lines))
    (out / "stages.json").write_text(json.dumps(stages, indent=2))
