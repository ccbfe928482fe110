"""`fsdbench bench`: speed figures (medians of repeated runs) written to results/perf.md."""

from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from fsdbench.errors import UserError


def _median_time(fn, repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def parse_cpuinfo(text: str) -> dict:
    """CPU model and the widest fp32 vector unit from /proc/cpuinfo text (the first processor's)."""
    model, flags = "", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and not model:
            model = value.strip()
        elif key == "flags" and not flags:
            flags = set(value.split())
    simd = next((name for flag, name in (("amx_tile", "AMX"), ("avx512f", "AVX-512"), ("avx2", "AVX2"),
                                         ("avx", "AVX"), ("sse2", "SSE2")) if flag in flags), "unknown")
    return {"model": model or platform.processor() or platform.machine(), "simd": simd}


def cpu_description() -> dict:
    """`parse_cpuinfo` of this machine (model and SIMD are "unknown" off Linux)."""
    try:
        return parse_cpuinfo(Path("/proc/cpuinfo").read_text())
    except OSError:
        return parse_cpuinfo("")


#: the point-mass environments (the checker rows; FSD-MP trains a recipe per environment on them)
POINT_MASS_ENVS = ("simple2d", "dense2d")


def gemm_peak_gflops(n: int = 2048, repeats: int = 5, dtype: str = "fp32") -> float:
    """Achieved GFLOP/s of one large square matrix product (float32, or bfloat16 with `dtype="bf16"`)
    at the current thread count: the machine's practical peak, against which a training step's
    GFLOP/s is judged. The same hardware name can hide different cores (a cloud VM's "AMD EPYC" with
    or without AVX-512), so it is measured."""
    import torch

    kind = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype]
    a, b = torch.randn(n, n, dtype=kind), torch.randn(n, n, dtype=kind)
    return 2 * n ** 3 / _median_time(lambda: a @ b, repeats, warmup=2) / 1e9


def checker_throughput(env_name: str, repeats: int = 5, all_classes: bool = True) -> float:
    """Configurations per second of the batched validity checker (random configurations):
    `all_classes` all three flags of every configuration, else the verdict (`configs_valid`)."""
    import torch

    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.registry import get_env

    env = get_env(env_name)
    ch = ValidityChecker(env, "extra")
    n = 200_000 if env.robot.dof == 2 else 65_536
    q = torch.as_tensor(env.robot.sample_uniform(n, np.random.default_rng(0)), dtype=torch.float32)
    _ = ch.grid  # built once per checker, outside the timing
    return n / _median_time(lambda: ch.config_flags(q, all_classes=all_classes), repeats)


#: trajectory families of the checker benchmark: (label, N)
CHECKER_FAMILIES = (("random waypoints", 64), ("straight lines", 1024), ("dataset trajectories", 64))


def checker_trajectories(env_name: str, family: str, N: int, count: int = 100) -> np.ndarray | None:
    """`count` trajectories of a benchmark family: waypoints uniform within the joint limits, straight
    joint-space lines between uniform configurations, or the work directory's dataset trajectories
    resampled to N (None without a dataset)."""
    from fsdbench.registry import get_env

    robot = get_env(env_name).robot
    rng = np.random.default_rng(1)
    if family == "random waypoints":
        return robot.sample_uniform(count * N, rng).reshape(count, N, robot.dof)
    if family == "straight lines":
        a, b = robot.sample_uniform(count, rng), robot.sample_uniform(count, rng)
        return np.linspace(a, b, N, axis=1)
    from fsdbench.data import dataset as ds

    try:
        data = ds.load(ds.find(env_name))
    except UserError:
        return None
    return data.at_resolution(N)[:count]


def checker_section(threads=(1, 2), say=print) -> list[str]:
    """The validity checker's throughput at each thread count: configurations/s and trajectories/s
    (coarse to fine with early exit, the default, and exhaustive: every configuration, as
    `check(exhaustive=True)` and the evaluation's collision intensity need)."""
    import torch

    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.registry import get_env

    before = torch.get_num_threads()
    lines = ["## Validity checker", "",
             "Random configurations: every flag of every configuration (`config_flags`), and the verdict alone "
             "(`configs_valid`, which skips the self test where an obstacle already collides). Trajectories: "
             "100 per family, `check` by default (coarse to fine, a trajectory dropped at its first failing "
             "level) and exhaustive (every configuration). docs/checker.md describes both.", "",
             "| env | threads | configurations/s, all flags | configurations/s, verdict |", "|---|---|---|---|"]
    configs = {}
    for env in (*POINT_MASS_ENVS, "spheres3d", "warehouse"):
        for t in threads:
            torch.set_num_threads(t)
            full, verdict = checker_throughput(env), checker_throughput(env, all_classes=False)
            configs[(env, t)] = verdict
            say(f"checker {env}, {t} thread(s): {full:,.0f} configs/s (all flags), {verdict:,.0f} (verdict)")
            lines.append(f"| {env} | {t} | {full:,.0f} | {verdict:,.0f} |")
    lines += ["", "| env | family | N | threads | trajectories/s | exhaustive trajectories/s | valid |",
              "|---|---|---|---|---|---|---|"]
    missing = False
    for env in ("spheres3d", "warehouse"):
        checker = ValidityChecker(get_env(env), "train")
        _ = checker.grid
        for family, N in CHECKER_FAMILIES:
            trajs = checker_trajectories(env, family, N)
            if trajs is None:
                missing = True
                lines.append(f"| {env} | {family} | {N} | -- | -- | -- | no dataset |")
                continue
            for t in threads:
                torch.set_num_threads(t)
                early = len(trajs) / _median_time(lambda c=checker, x=trajs: c.check(x), 3)
                full = len(trajs) / _median_time(lambda c=checker, x=trajs: c.check(x, exhaustive=True), 3)
                valid = checker.check(trajs).valid.mean()
                say(f"checker {env} {family} N={N}, {t} thread(s): {early:,.1f} traj/s (exhaustive {full:,.1f})")
                lines.append(f"| {env} | {family} | {N} | {t} | {early:,.1f} | {full:,.1f} | {valid:.0%} |")
    # the first 100 trajectories come from the first contexts, so a partial build measures the same ones
    lines += ["", "Dataset trajectories: the first 100 of the work directory's dataset, which its first contexts "
              "hold (`fsdbench dataset --env E --contexts 5` builds five of 20 trajectories each)"
              + ("; a row without a dataset says so." if missing else ".")]
    torch.set_num_threads(before)
    return lines + [""]


def bench_model(cls, env, batch: int, N: int, profile: str | None = None):
    """`cls.bench_model` at `profile` for a planner whose architecture depends on the profile (its
    bench_model takes one), else at the planner's default."""
    import inspect

    takes = "profile" in inspect.signature(cls.bench_model).parameters
    return cls.bench_model(env, batch, N, **({"profile": profile} if profile and takes else {}))


def checkpoint_step_flops(cls, env, checkpoint: dict) -> int | None:
    """FLOPs of one training step of a checkpoint's model at its training batch and N, from a fresh
    model of the same architecture (`cls.bench_model`); None where that architecture differs (a
    probe's `--set` the bench model does not know)."""
    model, batch = bench_model(cls, env, int(checkpoint["train_config"]["batch_size"]), int(checkpoint["train_N"]),
                               checkpoint.get("profile"))
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    if shapes != {k: tuple(v.shape) for k, v in checkpoint["ema_state_dict"].items()}:
        return None
    from fsdbench.diffusion.training import step_flops

    return step_flops(model, batch)


def training_step(method: str, env_name: str, batch: int = 128, N: int = 64, repeats: int = 20,
                  compile: bool = True, precision: str = "auto", profile: str | None = None) -> dict:
    """Median wall time of one training step (the training loop's own: forward, backward, clipping,
    AdamW, EMA) and achieved GFLOP/s; `compile` and `precision` as the training config's (the
    defaults: on, "auto"); `profile` picks the model of a planner whose architecture depends on it
    (FSD-MP's per-environment cpu recipes; None = the planner's bench default, the cpu profile)."""
    import torch

    from fsdbench.diffusion.ema import EMA
    from fsdbench.diffusion.training import TrainConfig, make_optimizer, prepare_model, train_step
    from fsdbench.registry import get_env, get_planner_class

    env = get_env(env_name)
    cls = get_planner_class(method)
    if not hasattr(cls, "bench_model"):
        raise UserError(f"{method} has no benchmark model")
    model, batch_data = bench_model(cls, env, batch, N, profile)
    # the planner's own training loss: its collision term included (fsdmp-cl, mpd-cl, ...)
    cfg = TrainConfig(compile=compile, precision=precision, **cls.train_settings(env_name, profile or "cpu"))
    from fsdbench.learned import collision_cost

    cost = collision_cost(env, cfg)
    opt = make_optimizer(model, cfg)
    ema = EMA(model, cfg.ema_decay, warmup=0)
    g = torch.Generator().manual_seed(0)

    def step():
        train_step(model, opt, ema, batch_data, g, cfg.grad_clip, 1, cfg, cost)

    from fsdbench.diffusion.training import step_flops

    flops = step_flops(model, batch_data, cfg, cost)
    # as the training loop runs it (torch.compile, whose compile is a warm-up; the precision)
    used = prepare_model(model, cfg)
    t = _median_time(step, repeats, warmup=3)
    return {"step_ms": 1000 * t, "gflops": flops / t / 1e9, "params": sum(p.numel() for p in model.parameters()),
            "compiled": bool(getattr(model, "training_compiled", False)), "precision": used}


def training_step_runs(cls, envs_2d: str) -> list[tuple[str, str | None]]:
    """The (environment, profile) rows of a learned planner's training step: `envs_2d` and the Panda
    at the planner's bench default, and for a planner with per-environment cpu recipes (FSD-MP) also
    every other point-mass environment whose recipe trains another model, and the paper profile
    where `envs_2d`'s recipe differs from it."""
    recipe = getattr(cls, "recipe", None)
    if recipe is None:
        return [(envs_2d, None), ("spheres3d", None)]
    model = recipe(envs_2d, "cpu").model
    others = [(e, None) for e in POINT_MASS_ENVS if e != envs_2d and recipe(e, "cpu").model != model]
    return [(envs_2d, None), *others, *([(envs_2d, "paper")] if model else []), ("spheres3d", None)]


def training_N(cls) -> int:
    """The grid a learned planner trains at: 64, or its `default_N` (mpd-retrain exists to be
    trained at its target N, 1024)."""
    return int(getattr(cls, "default_N", None) or 64)


def untrained_checkpoint(cls, env, N: int, directory: Path) -> Path:
    """A checkpoint of a freshly initialised model of `cls`'s architecture at training grid N.

    `fsdbench bench` times a learned planner that has no trained model in the workdir on one of
    these: the samplers run a fixed number of network evaluations and guidance steps whatever the
    weights (guidance masks nothing out; a collision-free sample just gets a zero gradient), so the
    time is that of the trained model's."""
    from fsdbench.diffusion.checkpoint import class_path, save_checkpoint

    model, _ = cls.bench_model(env, 1, N)
    state = model.state_dict()
    path = directory / f"{cls.name}-{env.name}-N{N}.pt"
    save_checkpoint(path, {"model_class": class_path(model), "init_args": model.init_args, "state_dict": state,
                           "ema_state_dict": state, "env": env.name, "step": 0})
    return path


def planning_times(method: str, env_name: str, Ns, samples: int = 100, repeats: int = 3,
                   untrained_dir: Path | None = None) -> dict:
    """Seconds to plan `samples` samples per (guided, N). A learned planner without a trained model
    is timed on `untrained_checkpoint`s when `untrained_dir` is given (out["untrained"] says so)."""
    from fsdbench.evaluation import queries
    from fsdbench.planner import Problem
    from fsdbench.registry import get_env, get_planner_class

    env = get_env(env_name)
    cls = get_planner_class(method)
    planner = cls(env)
    # A planner that optimises each sample on its own (GPMP: one factor graph per sample) is timed on
    # `bench_samples` samples and scaled to `samples`; the table says so.
    timed = min(samples, int(getattr(planner, "bench_samples", samples)))
    s, g = queries.load(env, "val", 1)
    out, missing, untrained = {}, None, {}

    def stand_in(N: int):
        train_N = N if cls.model_per_N else training_N(cls)
        if train_N not in untrained:
            path = untrained_checkpoint(cls, env, train_N, untrained_dir)
            untrained[train_N] = cls(env, checkpoint=path, **({"N": train_N} if cls.model_per_N else {}))
        return untrained[train_N]

    for guided, setting in ((False, "train"), (True, "extra")):
        for N in Ns:
            if not planner.supports(N):
                continue
            pr = Problem(env, setting, s[0], g[0])
            use = planner
            try:  # untimed: loads the model for this N and builds its caches
                use.plan(pr, 1, N, guided)
            except UserError as exc:  # no model for this N (mpd-retrain holds one checkpoint per N)
                if untrained_dir is None or not hasattr(cls, "bench_model"):
                    missing = exc
                    continue
                use = stand_in(N)
                use.plan(pr, 1, N, guided)
            big = N >= 1024  # one timed run at large N (each takes seconds)
            t = _median_time(lambda pr=pr, N=N, guided=guided, use=use: use.plan(pr, timed, N, guided),
                             1 if big else repeats, warmup=0 if big else 1)
            out[(guided, N)] = t * samples / timed
    if not out and missing is not None:
        raise missing  # nothing trained: the caller reports it and skips the method
    out["scaled_from"] = timed if timed < samples else None
    out["untrained"] = bool(untrained)
    return out


def dataset_throughput() -> dict:
    """Trajectories per minute per environment, from the stored per-context timings."""
    from fsdbench.data import dataset as ds
    from fsdbench.registry import env_names

    out = {}
    for name in env_names():
        try:
            data = ds.load(ds.find(name))
        except UserError:
            continue
        st = data.stats()
        busy = sum(st["timings_total_s"].values())
        out[name] = {"generated": st["generated"], "kept_fraction": st["kept_fraction"],
                     "traj_per_min_per_worker": 60 * st["generated"] / busy if busy else float("nan")}
    return out


SECTIONS = ("checker", "training", "planning", "dataset")


def run(out_dir: Path, methods: list[str], envs_2d: str = "simple2d", console=None,
        only: tuple[str, ...] = SECTIONS) -> Path:
    """Measure the `only` sections and write perf.md; the sections not measured keep their text from
    the existing perf.md."""
    from fsdbench.diffusion.training import resolve_precision
    from fsdbench.runtime import git_commit, torch_setup

    torch = torch_setup()
    say = console.print if console else print
    cpu, peak = cpu_description(), gemm_peak_gflops()
    peaks = {"fp32": peak}
    if resolve_precision("auto") == "bf16":  # the precision "auto" trains at here
        peaks["bf16"] = gemm_peak_gflops(dtype="bf16")
    say("GEMM peak: " + ", ".join(f"{k} {v:.1f} GFLOP/s" for k, v in peaks.items()))
    header = ["# Performance", "",
              f"Machine: {cpu['model']} ({cpu['simd']}), {os.cpu_count()} cores, "
              f"torch {torch.__version__}, {torch.get_num_threads()} threads; commit `{git_commit()}`; "
              f"{time.strftime('%Y-%m-%d %H:%M')}. Every figure is the median of repeated runs.", "",
              f"fp32 GEMM peak of this machine: {peak:.1f} GFLOP/s (a 2048 × 2048 matrix product at "
              f"{torch.get_num_threads()} threads)"
              + (f"; bf16: {peaks['bf16']:.1f} GFLOP/s" if "bf16" in peaks else "")
              + "; figures from another day or machine compare only through it.", "",
              "Regenerate: `fsdbench bench`; one section: `fsdbench bench --only checker` (or training, "
              "planning, dataset).", ""]
    path = out_dir / "perf.md"
    kept = _sections_of(path.read_text()) if path.exists() else {}
    if len(only) < len(SECTIONS):
        header.insert(3, f"Sections measured at this date: {', '.join(only)}; the others as they were.")
    builders = {"checker": lambda: checker_section(say=say),
                "training": lambda: training_section(methods, envs_2d, peaks, say),
                "planning": lambda: planning_section(methods, envs_2d, out_dir, say),
                "dataset": dataset_section}
    lines = list(header)
    for name in SECTIONS:
        part = builders[name]() if name in only else kept.get(name, [])
        lines += part
    out_dir.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines).rstrip() + "\n")
    return path


#: the heading each section of perf.md starts with
SECTION_HEADINGS = {"checker": "## Validity checker", "training": "## Training step",
                    "planning": "## Planning time", "dataset": "## Dataset throughput"}


def _sections_of(text: str) -> dict[str, list[str]]:
    """perf.md's sections by name, each its lines up to the next section."""
    out, current = {}, None
    for line in text.splitlines():
        name = next((n for n, h in SECTION_HEADINGS.items() if line.startswith(h)), None)
        if name:
            current = name
            out[name] = []
        elif line.startswith("## "):
            current = None
        if current:
            out[current].append(line)
    return {k: v + [""] if v and v[-1] else v for k, v in out.items()}


def training_section(methods: list[str], envs_2d: str, peaks: dict, say) -> list[str]:
    peak = peaks["fp32"]
    lines = ["## Training step (batch 128, at the method's training N)", "",
              "As the training loop runs it (`TrainConfig.compile`: torch.compile where the model offers it; "
              "`TrainConfig.precision`: the network's products in bf16 where \"auto\" picks it); `eager` is the "
              "same step uncompiled, for the methods that compile; `fp32` the same step at float32, for the "
              "steps that run bf16. The % is of the GEMM peak of the step's precision. Each method's model is its "
              "cpu profile's for that environment; `(paper profile)` is FSD-MP with the paper's network and loss, "
              "where its cpu recipe differs (planners/fsdmp/recipes.py).", "",
              "| method | env | N | params | compiled | precision | step (ms) | GFLOP/s | % of GEMM peak "
              "| eager step (ms) | fp32 step (ms) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    from fsdbench.registry import get_planner_class

    for m in methods:
        cls = get_planner_class(m)
        if not hasattr(cls, "bench_model"):
            continue
        N = training_N(cls)
        for env, profile in training_step_runs(cls, envs_2d):
            repeats = 20 if N <= 64 else 3
            kw = {"N": N, "repeats": repeats, "profile": profile}
            r = training_step(m, env, **kw)
            eager = training_step(m, env, compile=False, **kw)["step_ms"] if r["compiled"] else None
            fp32 = training_step(m, env, precision="fp32", **kw)["step_ms"] if r["precision"] != "fp32" else None
            label = f"{m} ({profile} profile)" if profile else m
            say(f"train step {label} {env} N={N}: {r['step_ms']:.1f} ms ({r['precision']}), "
                f"{r['gflops']:.1f} GFLOP/s"
                + (f" (eager {eager:.1f} ms)" if eager else "") + (f" (fp32 {fp32:.1f} ms)" if fp32 else ""))
            lines.append(f"| {label} | {env} | {N} | {r['params']:,} | {'yes' if r['compiled'] else 'no'} "
                         f"| {r['precision']} | {r['step_ms']:.1f} | {r['gflops']:.1f} "
                         f"| {100 * r['gflops'] / peaks.get(r['precision'], peak):.0f} "
                         f"| {'--' if eager is None else f'{eager:.1f}'} | {'--' if fp32 is None else f'{fp32:.1f}'} |")
    return lines + [""]


def planning_section(methods: list[str], envs_2d: str, out_dir: Path, say) -> list[str]:
    from fsdbench.evaluation.plots import _mpl

    Ns = (32, 64, 128, 256, 512, 1024, 2048)
    lines = [f"## Planning time, 100 samples, {envs_2d} (seconds)", "",
              "| method | setting | " + " | ".join(f"N={n}" for n in Ns) + " |", "|---|---|" + "---|" * len(Ns)]
    curves, any_untrained = {}, False
    with tempfile.TemporaryDirectory(prefix="fsdbench-bench-") as tmp:
        timings = {}
        for m in methods:
            try:
                timings[m] = planning_times(m, envs_2d, Ns, untrained_dir=Path(tmp))
            except UserError as exc:
                say(f"[yellow]skip {m}:[/] {exc}")
    for m, pt in timings.items():
        label = m if pt["scaled_from"] is None else f"{m} (timed on {pt['scaled_from']} samples, ×{100 // pt['scaled_from']})"
        if pt["untrained"]:
            label += " †"
            any_untrained = True
        for guided in (False, True):
            row = [f"{pt[(guided, n)]:.3f}" if (guided, n) in pt else "--" for n in Ns]
            lines.append(f"| {label} | {'extra, guided' if guided else 'train, prior'} | " + " | ".join(row) + " |")
            curves[f"{m}{' guided' if guided else ''}"] = {n: pt[(guided, n)] for n in Ns if (guided, n) in pt}
    if any_untrained:
        lines += ["", "† No trained model of this method was in the workdir, so it was timed on a freshly "
                  "initialised one of the same architecture (`untrained_checkpoint`): its sampler runs the same "
                  "network evaluations and guidance steps whatever the weights, so the time is the trained "
                  "model's."]
    if curves:
        plt = _mpl()
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for name, c in curves.items():
            ax.plot(sorted(c), [c[n] for n in sorted(c)], "o-", label=name)
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("N")
        ax.set_ylabel("planning time, 100 samples (s)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        out_dir.mkdir(parents=True, exist_ok=True)
        fig.savefig(out_dir / "perf_planning.png", dpi=110)
    return lines + [""]


def dataset_section() -> list[str]:
    lines = ["## Dataset throughput", "", "| env | generated | kept | trajectories/min per worker |",
              "|---|---|---|---|"]
    for env, r in dataset_throughput().items():
        lines.append(f"| {env} | {r['generated']} | {r['kept_fraction']:.1%} | {r['traj_per_min_per_worker']:.1f} |")
    return lines + [""]
