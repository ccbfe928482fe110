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
    figure_samples: int = 20  # per panel of the cross-resolution figure


PROFILES = {
    "smoke": ReproduceProfile(queries=3, samples=8, Ns=(64, 1024), ablation_Ns=(32, 64, 256), figure_samples=4),
    "cpu": ReproduceProfile(queries=50, samples=100, Ns=(64, 1024), ablation_Ns=(32, 64, 256, 512, 1024)),
    "paper": ReproduceProfile(queries=120, samples=100, Ns=(64, 1024), ablation_Ns=(32, 64, 256, 512, 1024)),
}


def run(profile: str, envs: list[str], out: Path, console, methods: list[str] | None = None,
        workers: int = 1, from_shipped: bool = False, yes: bool = False) -> None:
    """Every stage; `from_shipped`: no datasets or training, every learned planner evaluated with
    its shipped model (results/models/), after an estimate of the evaluation's wall time. The paper
    profile first shows its training time on the current device (`training_estimate`); on a CPU
    it runs only with `yes`."""
    import os

    from fsdbench.evaluation.runner import parse_methods
    from fsdbench.evaluation.store import ResultStore, record_last_store
    from fsdbench.registry import planner_names
    from fsdbench.runtime import workdir

    if profile not in PROFILES:
        raise UserError(f"unknown profile '{profile}'; valid: {', '.join(PROFILES)}")
    prof = PROFILES[profile]
    available = set(planner_names())
    table_methods = [m for m in (methods or parse_methods("all")) if m in available]
    out.mkdir(parents=True, exist_ok=True)
    home = workdir() / "reproduce" / (profile + ("-from-shipped" if from_shipped else ""))
    store = ResultStore(home / "store")
    record_last_store(store.root, profile)
    if from_shipped:
        console.print(estimate_text(profile, envs, table_methods))
    elif profile == "paper":
        from fsdbench.device import current

        text, hours = training_estimate(profile, envs, [*table_methods, *_ablation_methods(envs, available)])
        console.print(text)
        if current().type == "cpu" and not yes:
            raise UserError(f"the paper profile's training takes about {hours:,.0f} h on this CPU (estimate "
                            f"above); run it on an accelerator (--device), or add --yes to run it here")
    stages: list[dict] = []

    def stage(name: str, fn, command: str):
        t0 = time.perf_counter()
        console.rule(f"[bold]{name}")
        fn()
        stages.append({"stage": name, "seconds": round(time.perf_counter() - t0, 1), "command": command})

    source = os.environ.get("FSDBENCH_MODEL_SOURCE")
    if from_shipped:
        os.environ["FSDBENCH_MODEL_SOURCE"] = "shipped"  # resolve_model_path: the shipped model only
    try:
        for env_name in envs:
            _run_env(env_name, stage, profile, prof, table_methods, available, store, workers, from_shipped, console)
    finally:
        if source is None:
            os.environ.pop("FSDBENCH_MODEL_SOURCE", None)
        else:
            os.environ["FSDBENCH_MODEL_SOURCE"] = source
    _finish(store, out, envs, stage, stages, profile, prof, home, from_shipped, console)


def _run_env(env_name, stage, profile, prof, table_methods, available, store, workers, from_shipped, console):
    """One environment's stages: dataset and training (unless from shipped models), evaluations."""
    from fsdbench.evaluation.runner import EvalSpec
    from fsdbench.evaluation.runner import run as run_eval
    from fsdbench.registry import get_env

    abl = _ablation_methods([env_name], available)
    if not from_shipped:
        build_and_train(stage, env_name, get_env(env_name).dataset_config(profile), profile,
                        [*table_methods, *abl], workers, console)
    spec = EvalSpec([env_name], table_methods, ["train", "extra"], list(prof.Ns), prof.queries, prof.samples,
                    profile=profile, paper_cells_only=True)
    stage(f"eval {env_name}", lambda: _eval(run_eval, spec, store, console),
          f"fsdbench eval --env {env_name} --methods {','.join(table_methods)} --N {' '.join(map(str, prof.Ns))}"
          f" --queries {prof.queries} --samples {prof.samples} --profile {profile} --store {store.root}")
    if abl:
        abl_spec = EvalSpec([env_name], ["fsdmp", *abl], ["train"], list(prof.ablation_Ns), prof.queries,
                            prof.samples, profile=profile)
        stage(f"ablation eval {env_name}", lambda: _eval(run_eval, abl_spec, store, console),
              f"fsdbench eval --env {env_name} --methods ablation --setting train --N "
              f"{' '.join(map(str, prof.ablation_Ns))} --queries {prof.queries} --samples {prof.samples} "
              f"--store {store.root}")


def _finish(store, out: Path, envs, stage, stages, profile, prof, home, from_shipped, console) -> None:
    """The run's rows into out/per_query.csv (its cells replace theirs, the other cells stay), the
    tables and figures from that file, and the run's record."""
    import pandas as pd

    from fsdbench.evaluation.tables import QUERY_SET_NOTES, render, select_queries
    from fsdbench.runtime import git_commit

    if len(store.rows()):
        store.merge_into(out / "per_query.csv")
    rows = pd.read_csv(out / "per_query.csv") if (out / "per_query.csv").is_file() else store.rows()
    # a store kept from before the reference query set may hold other queries' rows too
    rows, note = select_queries(rows, "reference"), QUERY_SET_NOTES["reference"]
    for which in ("benchmark", "ablation"):
        for fmt, ext in (("md", "md"), ("csv", "csv"), ("latex", "tex")):
            (out / f"table_{which}.{ext}").write_text(render(rows, which, fmt, note=note))
    console.print(render(rows, "benchmark", "md", note=note))
    stage("figures", lambda: figures(rows, envs, out / "figures", console, prof.figure_samples),
          f"fsdbench plot ablation --env ENV --store {out / 'per_query.csv'}; fsdbench plot cross-resolution --env ENV")
    _write_readme(home, profile, envs, stages, git_commit(), prof, out, from_shipped)


def build_and_train(stage, env_name: str, cfg, profile: str, methods: list[str], workers: int, console) -> None:
    """The dataset stage of an environment, then a training stage per learned planner."""
    from fsdbench.data import dataset as ds_mod
    from fsdbench.registry import get_planner_class

    stage(f"dataset {env_name}",
          lambda: ds_mod.build(env_name, cfg, workers=workers, console=console),
          f"fsdbench dataset --env {env_name} --profile {profile} --workers {workers}")
    for m in methods:
        cls = get_planner_class(m)
        if not getattr(cls, "learned", False):
            continue
        n = 1024 if cls.model_per_N else 64
        stage(f"train {m} {env_name} N={n}",
              lambda cls=cls, n=n: cls.train(env_name, profile=profile, N=n, console=console),
              f"fsdbench train {m} --env {env_name} --profile {profile}" + (f" --N {n}" if n != 64 else ""))


def _ablation_methods(envs: list[str], available) -> list[str]:
    from fsdbench.evaluation.tables import ABL_ENVS, ABL_METHODS

    return [m for m in ABL_METHODS if m in available and m != "fsdmp"] if set(envs) & set(ABL_ENVS) else []


def training_estimate(profile: str, envs: list[str], methods: list[str], repeats: int = 2) -> tuple[str, float]:
    """(text, hours): each training stage's wall time on the current device, from a short timing of
    one step of each learned planner (per robot, at the profile's batch; eager) times the steps it
    trains at (`training_steps`)."""
    from fsdbench.device import current, describe
    from fsdbench.diffusion.training import TrainConfig
    from fsdbench.evaluation.bench import training_N, training_step
    from fsdbench.registry import get_env, get_planner_class

    batch = TrainConfig.for_profile(profile).batch_size
    step_s: dict = {}
    lines, total = [f"estimated training time ({profile} profile, {describe(current())}, one timed step "
                    f"of each planner at batch {batch}):"], 0.0
    for env_name in envs:
        robot = get_env(env_name).robot_name
        for m in dict.fromkeys(methods):
            cls = get_planner_class(m)
            if not getattr(cls, "learned", False):
                continue
            N = training_N(cls)
            if (m, robot) not in step_s:
                step_s[m, robot] = training_step(m, env_name, batch=batch, N=N, repeats=repeats,
                                                 compile=False, profile=profile)["step_ms"] / 1000
            steps = cls.training_steps(env_name, profile, N)
            hours = steps * step_s[m, robot] / 3600
            total += hours
            lines.append(f"  train {m} {env_name}: {steps:,} steps x {1000 * step_s[m, robot]:.0f} ms = {hours:,.1f} h")
    lines.append(f"  all training stages: {total:,.1f} h")
    return "\n".join(lines), total


def estimate_text(profile: str, envs: list[str], methods: list[str]) -> str:
    """The evaluation's expected wall time per environment, from the planning and checking times of
    the same cells in results/per_query.csv (cells it lacks are counted as unknown)."""
    import pandas as pd

    from fsdbench import shipped
    from fsdbench.evaluation.tables import NOT_APPLICABLE

    prof = PROFILES[profile]
    path = shipped.released_rows()
    cols = ["env", "method", "setting", "N", "samples", "plan_seconds", "check_seconds"]
    rows = pd.read_csv(path, usecols=cols) if path.is_file() else pd.DataFrame(columns=cols)
    # seconds per sample of a query (planning and checking), per cell
    per_sample = ((rows.plan_seconds + rows.check_seconds) / rows.samples).groupby(
        [rows.env, rows.method, rows.setting, rows.N]).mean()
    lines = [f"estimated evaluation time ({prof.queries} queries x {prof.samples} samples per cell, from the "
             f"released rows' times in {path}):"]
    for env_name in envs:
        known, unknown = 0.0, []
        for m in methods:
            for setting in ("train", "extra"):
                for N in prof.Ns:
                    if (m, N) in NOT_APPLICABLE:
                        continue
                    t = per_sample.get((env_name, m, setting, N))
                    if t is None or pd.isna(t):
                        unknown.append(f"{m} {setting} N={N}")
                    else:
                        known += float(t) * prof.queries * prof.samples
        lines.append(f"  {env_name}: {known / 60:.0f} min" + (f" + {len(unknown)} cells without a timing"
                                                             if unknown else ""))
    return "\n".join(lines)


def _eval(run_eval, spec, store, console):
    res = run_eval(spec, store, console=console)
    for note in res["notes"]:
        console.print(f"[yellow]note:[/] {note}")


def _write_readme(home: Path, profile: str, envs, stages, commit, prof, out: Path, from_shipped: bool) -> None:
    """The run's record (commit, host, stage wall times and commands) beside its store."""
    import os

    hw = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {platform.system()}"
    lines = [f"# Reproduction run ({profile} profile)", "",
             f"- commit: `{commit}`", f"- hardware: {hw} ({platform.node()})",
             f"- environments: {', '.join(envs)}",
             f"- evaluation: {prof.queries} queries x {prof.samples} samples, N = {list(prof.Ns)}; "
             f"ablation N = {list(prof.ablation_Ns)}",
             f"- tables and per-query rows: {out}",
             f"- date: {time.strftime('%Y-%m-%d %H:%M:%S')}", "", "| stage | wall time (s) | command |", "|---|---|---|"]
    lines += [f"| {s['stage']} | {s['seconds']} | `{s['command']}` |" for s in stages]
    lines += ["", "Regenerate everything: `fsdbench reproduce --profile " + profile + " --env " + ",".join(envs)
              + f" --out {out}" + (" --from-shipped" if from_shipped else "") + "` (stages already done are skipped).",
              ""]
    home.mkdir(parents=True, exist_ok=True)
    (home / "README.md").write_text("\n".join(lines))
    (home / "stages.json").write_text(json.dumps(stages, indent=2))


def figures(rows, envs: list[str], out: Path, console, samples: int = 20) -> None:
    """The released figures that need no training log: Table II against N per ablation environment,
    and the cross-resolution figure of every point-mass environment's fsdmp model."""
    from fsdbench.evaluation import plots, queries
    from fsdbench.evaluation.tables import ABL_ENVS, ABL_METHODS, METHOD_TITLES, valid_rate_curve
    from fsdbench.registry import get_env, make_planner

    out.mkdir(parents=True, exist_ok=True)
    for env_name in envs:
        if env_name in ABL_ENVS and len(rows):
            curves = {METHOD_TITLES[m]: valid_rate_curve(rows, env_name, m) for m in ABL_METHODS}
            plots.valid_vs_N_figure(curves, f"{env_name}: valid rate vs N (prior only)").savefig(
                out / f"ablation_{env_name}.png", dpi=110)
        env = get_env(env_name)
        if env.robot.dof == 2:
            planner = make_planner("fsdmp", env)
            try:
                planner.load()
            except UserError as exc:
                console.print(f"[yellow]note:[/] no cross-resolution figure for {env_name}: {exc}")
                continue
            s, g = queries.load(env, "eval", 1)
            plots.cross_resolution_figure(planner, env, "extra", s[0], g[0], samples=samples).savefig(
                out / f"cross_resolution_{env_name}.png", dpi=110)
