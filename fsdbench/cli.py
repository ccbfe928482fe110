"""fsdbench command line. Heavy modules (torch, pytorch_kinematics, ompl, gtsam) are imported inside
the commands that need them so that `fsdbench --help` stays instant."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import typer

from fsdbench.errors import UserError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Benchmark for Function-Space Diffusion for Motion Planning (FSD-MP) and baselines.")

WorkdirOpt = typer.Option(None, "--workdir", help="Artifacts home (default: $FSDBENCH_HOME or ./runs)")
ExecutorOpt = typer.Option("local", "--executor", help="local | ray: where the units run (ray: one task per "
                           "unit; pip install 'fsdbench\\[ray]')")
RayAddressOpt = typer.Option(None, "--ray-address", help="an existing Ray cluster (default: a local Ray "
                             "instance started here)")
DeviceOpt = typer.Option("auto", "--device", help="compute device of the learned stages: auto | cpu | cuda[:i] | mps "
                         "(auto: CUDA, then MPS, then the CPU)")
QuerySetOpt = typer.Option("reference", "--query-set",
                           help="reference: the queries whose endpoints clear the reference's inference cutoff "
                                "(0.05 beyond the radius) | dataset: every query of the stream")


def _console():
    """The console of every command; off a terminal (a pipe, a log) its tables keep their full width
    instead of rich's 80 columns."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=240)


def _set_workdir(workdir: Path | None) -> None:
    if workdir is not None:
        os.environ["FSDBENCH_HOME"] = str(workdir)


def _executor(name: str, address: str | None):
    from fsdbench.device import current
    from fsdbench.executors import make_executor

    return make_executor(name, address, num_gpus=1 if current().type == "cuda" else 0)


def _use_device(spec: str) -> None:
    """Make `--device` the process's device before any environment or model is built; say which."""
    from fsdbench import device
    from fsdbench.runtime import torch_setup

    torch_setup()
    device.use(spec, console=_console())


def probe_name(name: str) -> str:
    """A probe model's short name, checked: letters, digits, '.', '_' and '-' only."""
    import re

    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}", name):
        raise UserError(f"--probe '{name}': a probe name is 1-64 letters, digits, '.', '_' or '-'")
    return name


def parse_vector(text: str, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise UserError(f"{what} must be comma-separated numbers, got '{text}'") from None
    if not vals:
        raise UserError(f"{what} is empty")
    return vals


@app.command()
def envs():
    """List the registered environments."""
    from rich.table import Table

    from fsdbench.registry import env_names, get_env

    table = Table(title="environments")
    for col in ("environment", "robot", "dof", "obstacles train", "obstacles extra", "workspace limits"):
        table.add_column(col)
    for name in env_names():
        env = get_env(name)
        lo, hi = env.workspace
        table.add_row(name, env.robot_name, str(env.robot.dof), str(len(env.fixed)),
                      f"{len(env.fixed)} + {len(env.extra)}", f"{list(lo)} .. {list(hi)}")
    _console().print(table)


@app.command()
def planners():
    """List the registered planners."""
    from rich.table import Table

    from fsdbench.registry import get_planner_class, planner_names

    table = Table(title="planners")
    table.add_column("planner")
    table.add_column("description")
    for name in planner_names():
        table.add_row(name, get_planner_class(name).description)
    _console().print(table)


@app.command()
def show(env: str = typer.Option(..., "--env"), setting: str = typer.Option("extra", "--setting"),
         q: str = typer.Option(None, "--q", help="robot configuration to draw (comma-separated)"),
         out: Path = typer.Option(None, "--out", help="PNG file (default: <workdir>/figures/<env>-<setting>.png)")):
    """Draw an environment (extra obstacles in red); for the Panda, the arm at --q."""
    from fsdbench.env import check_setting
    from fsdbench.evaluation.plots import environment_figure
    from fsdbench.registry import get_env
    from fsdbench.runtime import workdir

    e = get_env(env)
    check_setting(setting)
    qv = None
    if q is not None:
        qv = e.robot.validate_q(parse_vector(q, "--q"))
    elif e.robot.dof == 7:
        qv = (e.robot.q_lower + e.robot.q_upper) / 2
    out = out or workdir() / "figures" / f"{env}-{setting}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = environment_figure(e, setting, q=qv)
    fig.savefig(out, dpi=120)
    _console().print(f"wrote {out}")


@app.command()
def fk(robot: str = typer.Option("panda", "--robot"), q: str = typer.Option(..., "--q"),
       as_json: bool = typer.Option(False, "--json", help="print JSON")):
    """Forward kinematics: link origins and collision spheres in the world frame."""
    from fsdbench.geometry.robots import make_robot
    from fsdbench.runtime import torch_setup

    r = make_robot(robot)
    qv = r.validate_q(parse_vector(q, "--q"))  # validate before the torch import: bad input fails fast
    torch = torch_setup()
    qt = torch.as_tensor(qv, dtype=torch.float64)
    links = {k: [round(float(x), 6) for x in v] for k, v in r.links(qt).items()}
    centres = r.spheres(qt).numpy()
    spheres = [[round(float(x), 6) for x in c] + [float(rad)] for c, rad in zip(centres, r.sphere_radii, strict=True)]
    if as_json:
        typer.echo(json.dumps({"links": links, "spheres": spheres}))
        return
    from rich.table import Table

    t = Table(title=f"{robot} FK")
    t.add_column("frame")
    t.add_column("origin (x, y, z)")
    for k, v in links.items():
        t.add_row(k, str(v))
    _console().print(t)
    _console().print(f"{len(spheres)} collision spheres")


def load_trajectories(path: Path):
    import numpy as np

    if not path.exists():
        raise UserError(f"file not found: {path}")
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise UserError(f"cannot read {path} as a .npy array ({type(exc).__name__}); "
                        "expected a float array [B, N, dof] or [N, dof]") from None
    if isinstance(arr, np.lib.npyio.NpzFile):
        raise UserError(f"{path} is an .npz archive; expected a .npy array [B, N, dof]")
    if not np.issubdtype(arr.dtype, np.floating) and not np.issubdtype(arr.dtype, np.integer):
        raise UserError(f"{path} holds {arr.dtype} data; expected a float array [B, N, dof]")
    return arr.astype(np.float64)


@app.command()
def check(traj: Path = typer.Argument(..., help="TRAJ.npy: float array [B, N, dof] or [N, dof]"),
          env: str = typer.Option(..., "--env"), setting: str = typer.Option("train", "--setting"),
          checker: str = typer.Option("exact", "--checker", help="exact | mpd"),
          margin: float = typer.Option(0.0, "--margin", help="extra clearance (exact checker)"),
          as_json: bool = typer.Option(False, "--json")):
    """Check trajectories with the validity checker; print per trajectory whether and why it fails."""
    import numpy as np

    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.registry import get_env

    e = get_env(env)
    arr = load_trajectories(traj)
    if arr.ndim not in (2, 3) or arr.shape[-1] != e.robot.dof:
        raise UserError(f"{traj.name}: expected shape [B, N, {e.robot.dof}] or [N, {e.robot.dof}] for {env}, "
                        f"got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise UserError(f"{traj.name} contains NaN or infinite values")
    res = ValidityChecker(e, setting, checker=checker, margin=margin).check(arr)
    if as_json:
        typer.echo(json.dumps(res.to_json()))
        return
    from rich.table import Table

    t = Table(title=f"{traj.name}: {int(res.valid.sum())}/{len(res.valid)} valid ({env}, {setting}, {checker})")
    t.add_column("#")
    t.add_column("valid")
    t.add_column("reason")
    t.add_column("checked configs")
    for i, (v, r, n) in enumerate(zip(res.valid, res.reason, res.n_checked, strict=True)):
        t.add_row(str(i), "yes" if v else "no", r, str(int(n)))
    _console().print(t)


@app.command()
def dataset(env: str = typer.Option(..., "--env", help="environment name or 'all'"),
            profile: str = typer.Option("cpu", "--profile", help="smoke | cpu | paper"),
            contexts: int = typer.Option(None, "--contexts", help="override the number of contexts"),
            per_context: int = typer.Option(None, "--per-context", help="override trajectories per context"),
            seed: int = typer.Option(None, "--seed"),
            clearance: float = typer.Option(None, "--clearance",
                                            help="cutoff c beyond the collision radius for start/goal, RRT "
                                                 "and the GPMP hinge (default: the reference's, 0.02 point "
                                                 "mass / 0.05 Panda)"),
            gpmp_clearance: float = typer.Option(None, "--gpmp-clearance",
                                                 help="cutoff of the GPMP hinge only (start/goal and RRT keep "
                                                      "--clearance or the default)"),
            simplify: bool = typer.Option(None, "--simplify/--no-simplify",
                                          help="shortcut each RRTConnect path (OMPL reduceVertices, partialShortcutPath) before GPMP "
                                               "(default: the profile's)"),
            gpmp_iters: int = typer.Option(None, "--gpmp-iters", help="at most this many GPMP iterations "
                                                                       "(default: the profile's, 100)"),
            gpmp_sigma_gp: float = typer.Option(None, "--gpmp-sigma-gp",
                                                help="GPMP's GP prior sigma, Q_c = sigma^2 I; smaller: smoother "
                                                     "paths (default: the reference's, 0.01 point mass / 0.1 Panda)"),
            gpmp_tol: float = typer.Option(None, "--gpmp-tol",
                                           help="GPMP stops when the relative error decrease is below this; 0 "
                                                "runs every --gpmp-iters iteration (default 0.001)"),
            workers: int = typer.Option(1, "--workers", help="processes"),
            shard: str = typer.Option(None, "--shard", help="i/n: build the i-th of n disjoint parts"),
            stats: bool = typer.Option(False, "--stats", help="print statistics of the existing dataset"),
            plot: Path = typer.Option(None, "--plot", help="draw the trajectories to this PNG"),
            export: Path = typer.Option(None, "--export", help="write one portable .npz"),
            executor: str = ExecutorOpt, ray_address: str = RayAddressOpt,
            workdir: Path = WorkdirOpt):
    """Build (or resume) the expert dataset: RRTConnect paths refined by GPMP, validity-filtered."""
    _set_workdir(workdir)
    from fsdbench.data import dataset as ds_mod
    from fsdbench.registry import parse_env_list

    console = _console()
    run_on = None if (stats or plot or export) else _executor(executor, ray_address)
    for name in parse_env_list(env):
        from fsdbench.registry import get_env

        cfg = get_env(name).dataset_config(profile, contexts=contexts, per_context=per_context, seed=seed,
                                           clearance=clearance, gpmp_clearance=gpmp_clearance,
                                           rrt_simplify=simplify, gpmp_max_iters=gpmp_iters,
                                           gpmp_sigma_gp=gpmp_sigma_gp, gpmp_relative_tol=gpmp_tol)
        root = ds_mod.dataset_dir(name, cfg)
        if not (stats or plot or export):
            ds_mod.build(name, cfg, workers=workers, shard=shard, console=console, executor=run_on)
        if not (root / "dataset.json").exists():
            raise UserError(f"no dataset at {root}; run `fsdbench dataset --env {name} --profile {profile}`")
        data = ds_mod.load(root)
        st = data.stats()
        if stats:
            st["shape"] = data.shape_stats()
            st.update(_straight_line_queries(name))
        if stats or not (plot or export):
            _print_stats(console, name, root, st)
        if plot:
            from fsdbench.evaluation.plots import environment_figure

            plot.parent.mkdir(parents=True, exist_ok=True)
            sel = data.trajs[:: max(1, len(data.trajs) // 200)]
            environment_figure(data_env := get_env(name), "train", trajs=sel,
                               title=f"{data_env.name}: {len(data.trajs)} trajectories"
                                     + (f" (clearance {cfg.clearance})" if cfg.clearance is not None else "")
                                     + (f" (GPMP clearance {cfg.gpmp_clearance})"
                                        if cfg.gpmp_clearance is not None else "")
                               ).savefig(plot, dpi=120)
            console.print(f"wrote {plot}")
        if export:
            ds_mod.export(data, export)
            console.print(f"wrote {export} ({len(data.trajs)} trajectories)")


def _distilled_path(spec: str) -> Path:
    """A distilled dataset's directory from a path or a name under <workdir>/distilled/."""
    from fsdbench.runtime import workdir

    path = Path(spec)
    if not path.is_dir() and (workdir() / "distilled" / spec).is_dir():
        path = workdir() / "distilled" / spec
    if not path.is_dir():
        have = sorted(p.name for p in (workdir() / "distilled").glob("*") if p.is_dir())
        raise UserError(f"--extra-data {spec}: no such distilled dataset; "
                        + (f"found: {', '.join(have)}" if have else "run `fsdbench distill --env ENV` first"))
    return path


@app.command()
def distill(env: str = typer.Option(..., "--env"),
            teacher: str = typer.Option("fsdmp", "--teacher", help="a trained guided planner, or planner@tag"),
            queries: int = typer.Option(1500, "--queries", help="fresh start-goal pairs to try"),
            samples: int = typer.Option(2, "--samples", help="guided samples per pair"),
            per_query: int = typer.Option(2, "--per-query", help="valid samples kept per pair (at most)"),
            detours_only: bool = typer.Option(True, "--detours-only/--all-pairs",
                                              help="only pairs whose straight joint-space line is invalid"),
            batch: int = typer.Option(64, "--batch", help="pairs sampled together"),
            seed: int = typer.Option(0, "--seed"),
            workdir: Path = WorkdirOpt):
    """Build (or resume) a distilled dataset: the teacher's guided samples on fresh start-goal pairs
    (drawn as the expert dataset draws them), validity-filtered; train on it with `--extra-data`."""
    _set_workdir(workdir)
    from fsdbench.data import distill as distill_mod
    from fsdbench.registry import get_env

    get_env(env)
    cfg = distill_mod.DistillConfig(queries=queries, samples=samples, per_query=per_query,
                                    detours_only=detours_only, batch=batch, seed=seed)
    console = _console()
    root = distill_mod.build(env, teacher, cfg, console=console)
    data = distill_mod.load(root)
    console.print(f"{root}: {len(data.contexts)} pairs, {len(data.trajs)} paths kept "
                  f"({sum(c['generated'] for c in data.contexts)} drawn); train on it with "
                  f"`fsdbench train fsdmp --env {env} --extra-data {root.name}`")


def _straight_line_queries(env_name: str, count: int = 50) -> dict:
    """The share of the first `count` validation reference queries whose straight line is valid."""
    import numpy as np

    from fsdbench.evaluation import queries
    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.registry import get_env

    env = get_env(env_name)
    _, starts, goals = queries.select(env, "train", count, kind="val")
    lines = np.linspace(starts, goals, 64, axis=1)
    return {"queries_straight_line_valid": float(ValidityChecker(env, "train").check(lines).valid.mean()),
            "queries_counted": count}


def _print_stats(console, name, root, st):
    from rich.table import Table

    t = Table(title=f"dataset {root.name}")
    t.add_column("quantity")
    t.add_column("value")
    for k in ("contexts", "generated", "kept", "rrt_failures", "gpmp_failures", "rrt_capped"):
        t.add_row(k, str(st[k]))
    t.add_row("kept fraction", f"{st['kept_fraction']:.1%}")
    t.add_row("path length mean ± std", f"{st['path_length_mean']:.3f} ± {st['path_length_std']:.3f}")
    t.add_row("path length min / max", f"{st['path_length_min']:.3f} / {st['path_length_max']:.3f}")
    for k, v in st["timings_total_s"].items():
        t.add_row(f"time {k} (sum over contexts)", f"{v:.1f} s")
    t.add_row("size on disk", f"{st['bytes_on_disk'] / 1e6:.2f} MB")
    shape = st.get("shape", {})
    if shape:
        t.add_row("path length / straight distance (median)", f"{shape['length_ratio']:.2f}")
        t.add_row("∫‖d²q/dτ²‖² dτ (median)", f"{shape['accel_energy']:.3g}")
        t.add_row("largest joint excursion beyond start-goal (median)", f"{shape['excursion']:.3f}")
        t.add_row("spread of a context's paths, RMS (median)", f"{shape['context_spread']:.3f}")
        t.add_row("contexts a straight line solves", f"{shape['straight_line_valid']:.1%}")
    if "queries_straight_line_valid" in st:
        t.add_row(f"validation queries a straight line solves (first {st['queries_counted']}, train setting)",
                  f"{st['queries_straight_line_valid']:.1%}")
    console.print(t)
    if st["rrt_capped"]:
        console.print(f"[yellow]note:[/] {st['rrt_capped']} RRTConnect run(s) stopped at the wall-clock cap "
                      "(rrt_time_limit), not the iteration count: their contexts depend on the host's speed and "
                      "load, so a rebuild may keep other trajectories (docs/datasets.md)")


@app.command()
def train(method: str = typer.Argument(..., help="a learned planner, e.g. fsdmp"),
          env: str = typer.Option(None, "--env", help="environment(s), comma-separated; default: all with a dataset"),
          profile: str = typer.Option("cpu", "--profile", help="smoke | cpu | paper"),
          steps: int = typer.Option(None, "--steps", help="override the number of training steps"),
          N: int = typer.Option(64, "--N", help="training resolution"),
          eval_every: int = typer.Option(None, "--eval-every", help="learning-curve evaluation period (steps)"),
          dataset_profile: str = typer.Option(None, "--dataset-profile", help="dataset profile (default: --profile)"),
          seed: int = typer.Option(None, "--seed"),
          contexts: int = typer.Option(None, "--contexts",
                                       help="train on the dataset's first K contexts (data-scaling runs)"),
          set_: list[str] = typer.Option(None, "--set", help="KEY=VALUE of the model or training config "
                                         "(repeatable; fsdmp and its variants, mpd, mpd-spline): a probe model, named by "
                                         "--probe, its learning curve (--eval-every) in its log.jsonl; the "
                                         "default model is untouched"),
          probe: str = typer.Option(None, "--probe", help="short name of the probe model that --set trains: "
                                    "models/<method>/<env>-<NAME>, evaluated as <method>@<NAME> (default: "
                                    "the settings, set-KEYVALUE-...)"),
          budget_tflop: float = typer.Option(None, "--budget-tflop",
                                             help="training compute in TFLOP (forward + backward, counted): sets "
                                                  "the steps from the measured FLOPs of one step"),
          keep_every: int = typer.Option(None, "--keep-every",
                                         help="also keep every K-th step's checkpoint (step-K.pt beside last.pt)"),
          extra_data: str = typer.Option(None, "--extra-data",
                                         help="a distilled dataset (`fsdbench distill`; a directory, or its "
                                              "name under <workdir>/distilled/) trained on after the expert "
                                              "data; the model goes to models/<method>/<env>-distilled-<key>-<P>pairs"),
          device: str = DeviceOpt, workdir: Path = WorkdirOpt):
    """Train a learned planner; re-running the same command resumes from the last checkpoint."""
    _set_workdir(workdir)
    _use_device(device)
    import inspect

    from fsdbench.config import check_profile
    from fsdbench.registry import env_names, get_env, get_planner_class

    check_profile(profile)
    cls = get_planner_class(method)
    if not getattr(cls, "learned", False):
        raise UserError(f"planner '{method}' has nothing to train")
    if getattr(cls, "model_of", None):
        raise UserError(f"planner '{method}' samples the {cls.model_of} models (a sampler variant); "
                        f"train {cls.model_of}")
    extra = {}
    if extra_data is not None:
        if "extra_data" not in inspect.signature(cls.train).parameters:
            raise UserError(f"planner '{method}' takes no --extra-data (fsdmp and its variants do)")
        extra["extra_data"] = _distilled_path(extra_data)
    if N < 3:
        raise UserError(f"--N must be at least 3, got {N}")
    if set_:
        from fsdbench.config import parse_settings, settings_tag
        from fsdbench.diffusion.training import TrainConfig

        if cls.settable_config is None:
            from fsdbench.registry import planner_names

            takers = [n for n in planner_names() if getattr(get_planner_class(n), "settable_config", None)]
            raise UserError(f"planner '{method}' takes no --set; planners that do: {', '.join(takers)}")
        # the keys with an option of their own are set by that option only
        model_over, train_over = parse_settings(set_, cls.settable_config, TrainConfig,
                                                exclude=("profile", "steps", "eval_every", "seed"))
        extra.update(model_over, train_overrides=train_over, tag=probe_name(probe) if probe else settings_tag(set_))
    elif probe:
        raise UserError("--probe names the model that --set trains; give the settings with --set KEY=VALUE")
    if budget_tflop is not None and steps is not None:
        raise UserError("--budget-tflop and --steps both set the number of steps; give one")
    if keep_every is not None and keep_every < 1:
        raise UserError(f"--keep-every must be at least 1, got {keep_every}")
    budget = {k: v for k, v in (("budget_tflop", budget_tflop), ("keep_every", keep_every)) if v is not None}
    if budget:
        extra["train_overrides"] = {**extra.get("train_overrides", {}), **budget}
    console = _console()
    if env is None:
        from fsdbench.runtime import workdir as wd

        names = [n for n in env_names() if any((wd() / "datasets").glob(f"{n}-{dataset_profile or profile}-*"))]
        if not names:
            raise UserError(f"no datasets found for profile {dataset_profile or profile}; "
                            f"run `fsdbench dataset --env <env> --profile {dataset_profile or profile}` first")
        console.print(f"training {method} on every environment with a dataset: {', '.join(names)}")
    else:
        names = [n.strip() for n in env.split(",")]
        for n in names:
            get_env(n)
    for name in names:
        path = cls.train(name, profile=profile, steps=steps, N=N, console=console, eval_every=eval_every,
                         dataset_profile=dataset_profile, seed=seed, contexts=contexts, **extra)
        console.print(f"checkpoint: {path}")


@app.command()
def tune(method: str = typer.Argument(..., help="a learned planner, e.g. fsdmp"),
         env: str = typer.Option(..., "--env"),
         profile: str = typer.Option("cpu", "--profile", help="smoke | cpu | paper"),
         steps: int = typer.Option(None, "--steps", help="the budget of every setting, in steps"),
         budget_tflop: float = typer.Option(None, "--budget-tflop",
                                            help="the budget of every setting, in TFLOP (default: the "
                                                 "environment's budget at the profile)"),
         queries: int = typer.Option(20, "--queries", help="validation queries per setting"),
         samples: int = typer.Option(20, "--samples", help="samples per query"),
         guidance: bool = typer.Option(False, "--guidance",
                                       help="score the guidance grid of the planner's model instead (guided "
                                            "valid rate at N=64, extra obstacles; trains nothing)"),
         workdir: Path = WorkdirOpt):
    """Train every setting of the planner's tuning grid at one budget and score it on the validation
    queries (valid rate at N=64, prior only); re-running resumes. Writes <workdir>/tuning/*.csv.
    With --guidance: the same protocol for the planner's guidance settings."""
    _set_workdir(workdir)
    from fsdbench.config import check_profile
    from fsdbench.registry import get_env
    from fsdbench.tuning import tune as run_tuning
    from fsdbench.tuning import tune_guidance

    check_profile(profile)
    get_env(env)
    if guidance:
        if steps is not None or budget_tflop is not None:
            raise UserError("--guidance trains nothing: drop --steps / --budget-tflop")
        tune_guidance(method, env, profile, queries, samples, console=_console())
        return
    run_tuning(method, env, profile, steps, budget_tflop, queries, samples, console=_console())


@app.command()
def release(method: str = typer.Argument(..., help="a learned planner, e.g. fsdmp"),
            env: str = typer.Option(..., "--env"),
            N: int = typer.Option(None, "--N", help="the model's resolution (per-N planners: mpd-retrain)"),
            precision: str = typer.Option("auto", "--precision",
                                          help="auto (the cheapest within 1 point of fp32 on the validation "
                                               "queries) | fp32 | fp16 | bf16"),
            workdir: Path = WorkdirOpt):
    """Ship a trained work-directory model: its EMA weights (safetensors) and manifest into
    results/models/<method>/<env>[-N<N>]/, after checking that it loads and plans."""
    _set_workdir(workdir)
    from fsdbench import shipped

    shipped.release_model(method, env, N, precision, console=_console())


@app.command()
def models():
    """List the shipped models: budget, storage, and the table cells they back."""
    from rich.table import Table

    from fsdbench import shipped

    found = shipped.shipped_models()
    if not found:
        raise UserError(f"no shipped models under {shipped.root()}")
    cells = shipped.backed_cells()

    def number(value, fmt: str = ",") -> str:
        return format(value, fmt) if isinstance(value, int | float) else "?"

    t = Table(title=f"shipped models ({shipped.root()})")
    for col in ("method", "env", "parameters", "MB", "precision", "steps", "train min", "host CPU", "sha256",
                "cells backed"):
        t.add_column(col)
    for directory, m in found:
        budget = m.get("budget", {})
        backs = cells.get(m.get("weights_sha256", "")[:16]) or cells.get(m.get("source_checkpoint", ""), "none")
        t.add_row(m.get("method", directory.parent.name), directory.name, number(m.get("parameters")),
                  number(m.get("weights_bytes", 0) / 1e6, ".2f"), str(m.get("precision", "?")),
                  number(budget.get("steps")), number(budget.get("train_minutes"), ".1f"),
                  str(budget.get("host_cpu", "?")), m.get("weights_sha256", "")[:12], backs)
    _console().print(t)


@app.command()
def plan(method: str = typer.Option(..., "--method", help="a planner, or planner@tag for a probe model "
                                    "(the models/<planner>/<env>-<tag> that `train --set` wrote)"),
         env: str = typer.Option(..., "--env"),
         setting: str = typer.Option("train", "--setting"),
         start: str = typer.Option(None, "--start"), goal: str = typer.Option(None, "--goal"),
         query: int = typer.Option(None, "--query", help="query K of the fixed evaluation stream (the store's query column)"),
         N: int = typer.Option(64, "--N"), samples: int = typer.Option(100, "--samples"),
         guide: bool = typer.Option(None, "--guide/--no-guide", help="default: guided in 'extra', prior in 'train'"),
         seed: int = typer.Option(0, "--seed"),
         sampling_steps: int = typer.Option(None, "--sampling-steps",
                                            help="denoising steps of fsdmp (and its variants) or mpd-spline (default: theirs)"),
         out: Path = typer.Option(None, "--out", help="write the samples \\[samples, N, dof] to this .npy"),
         device: str = DeviceOpt, workdir: Path = WorkdirOpt):
    """Plan one query; print the valid count (validity checker) and the planning time."""
    _set_workdir(workdir)
    _use_device(device)
    import time

    import numpy as np

    from fsdbench.env import check_setting
    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.planner import Problem
    from fsdbench.registry import get_env, get_method_class, make_planner

    e = get_env(env)
    check_setting(setting)
    get_method_class(method)
    if samples < 1:
        raise UserError("--samples must be at least 1")
    if query is not None:
        from fsdbench.evaluation import queries

        s_all, g_all = queries.load(e, "eval", max(120, query + 1))
        if not 0 <= query < len(s_all):
            raise UserError(f"--query must be in 0..{len(s_all) - 1}")
        q_s, q_g = s_all[query], g_all[query]
    elif start is not None and goal is not None:
        q_s, q_g = parse_vector(start, "--start"), parse_vector(goal, "--goal")
    else:
        raise UserError("give --start and --goal, or --query K")
    problem = Problem(e, setting, np.array(q_s), np.array(q_g))
    if sampling_steps is not None and sampling_steps < 1:
        raise UserError("--sampling-steps must be at least 1")
    planner = make_planner(method, e, seed=seed, **({"steps": sampling_steps} if sampling_steps else {}))
    planner.check_N(N)
    guided = (setting == "extra") if guide is None else guide
    if getattr(planner, "learned", False):
        planner.load()
        from fsdbench.learned import print_model_origin

        print_model_origin(_console(), planner)
    t0 = time.perf_counter()
    trajs = planner.plan(problem, samples, N, guide=guided)
    dt = time.perf_counter() - t0
    res = ValidityChecker(e, setting).check(trajs)
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        np.save(out, trajs)
    _console().print(f"{method} on {env}/{setting}, N={N}, {'guided' if guided else 'prior only'}: "
                     f"{int(res.valid.sum())}/{samples} valid; planning time {dt:.3f} s"
                     + (f"; wrote {out}" if out else ""))


@app.command()
def diagnose(method: str = typer.Argument("fsdmp", help="fsdmp or one of its variants (planner@tag: a probe model)"),
             env: str = typer.Option(..., "--env"),
             paths: int = typer.Option(400, "--paths", help="training paths to start from"),
             seed: int = typer.Option(0, "--seed"), device: str = DeviceOpt, workdir: Path = WorkdirOpt):
    """Where a trained FSD-MP model loses validity: the chain begun from noised training paths at
    each step, and the error of one x̂₀ estimate against that of its noisy input, per t."""
    _set_workdir(workdir)
    _use_device(device)
    from rich.table import Table

    from fsdbench.evaluation import diagnostics
    from fsdbench.registry import get_env, get_method_class, make_planner

    e = get_env(env)
    cls = get_method_class(method)
    if not hasattr(cls, "ddim_steps"):
        raise UserError(f"diagnose needs a function-space diffusion planner (fsdmp and its variants), not {method}")
    if paths < 1:
        raise UserError("--paths must be at least 1")
    planner = make_planner(method, e)
    console = _console()
    from fsdbench.learned import print_model_origin

    print_model_origin(console, planner)
    x, q_s, q_g = diagnostics.training_paths(planner, paths, seed)
    steps, eta = planner.ddim_steps, planner.eta
    chain = Table(title=f"{method} on {env}: chain begun from {len(x)} noised training paths "
                        f"({steps} steps, eta {eta})")
    for col in ("start step", "t", "valid"):
        chain.add_column(col, justify="right")
    for r in diagnostics.chain_from_data(planner, x, q_s, q_g, [0, 7, 13, 17, 20, 22, 24], steps, eta, seed):
        chain.add_row(str(r["start_step"]), f"{r['t']:.2f}", f"{100 * r['valid']:.1f} %")
    console.print(chain)
    err = Table(title="largest waypoint error along a path (median over paths)")
    for col in ("t", "x̂₀", "noisy input"):
        err.add_column(col, justify="right")
    for r in diagnostics.denoising_error(planner, x, q_s, q_g, [0.005, 0.02, 0.05, 0.1, 0.2, 0.4], seed):
        err.add_row(f"{r['t']:.3f}", f"{r['x0_error']:.4f}", f"{r['input_error']:.4f}")
    console.print(err)


def _store(store: Path | None):
    from fsdbench.evaluation.store import ResultStore
    from fsdbench.runtime import workdir as wd

    return ResultStore(store or wd() / "store")


def _store_rows(store: Path | None, profile: str | None = None):
    """The rows of a results store or of a consolidated per-query CSV (e.g. results/per_query.csv),
    and which one was read. With neither `store` nor `profile`: the store the last `eval` or
    `reproduce` in this work directory wrote, else results/per_query.csv."""
    import pandas as pd

    from fsdbench.evaluation.store import ResultStore, last_store

    if store is None:
        store = last_store(profile)
        if store is None:
            raise UserError(f"nothing was reproduced with --profile {profile} in this work directory; "
                            f"run `fsdbench reproduce --profile {profile}` first")
    if not store.exists():
        raise UserError(f"no results store at {store}; give --store a store directory or a per-query CSV "
                        "(e.g. results/per_query.csv), or run `fsdbench eval` first")
    if store.suffix == ".csv":
        return pd.read_csv(store), store
    if not store.is_dir():
        raise UserError(f"--store {store} is neither a results store directory nor a per-query .csv")
    return ResultStore(store).rows(), store


@app.command("eval")
def eval_cmd(env: str = typer.Option("all", "--env", help="all | env1,env2"),
             methods: str = typer.Option("all", "--methods", help="all | ablation | m1,m2; m@tag: the probe "
                                         "model models/<m>/<env>-<tag> that `train --set` wrote, "
                                         "stored and tabled as its own method"),
             N: list[int] = typer.Option([64, 1024], "--N", help="resolutions (repeat or space-separated)"),
             setting: str = typer.Option("both", "--setting", help="train | extra | both"),
             queries: int = typer.Option(120, "--queries"), samples: int = typer.Option(100, "--samples"),
             profile: str = typer.Option("cpu", "--profile"), seed: int = typer.Option(0, "--seed"),
             shard: str = typer.Option(None, "--shard", help="i/n: the i-th of n disjoint parts of the queries"),
             checker: str = typer.Option("exact", "--checker", help="exact | mpd"),
             store: Path = typer.Option(None, "--store", help="results store (default <workdir>/store, or "
                                        "<workdir>/store-val for --stream val)"),
             query_set: str = QuerySetOpt,
             stream: str = typer.Option("eval", "--stream",
                                        help="eval: the tables' queries | val: the validation queries, for "
                                             "tuning (never tune on eval)"),
             reuse: Path = typer.Option(None, "--reuse",
                                        help="a per-query CSV (results/per_query.csv): its rows of the same "
                                             "model, settings, samples, seed and checker are copied, not "
                                             "recomputed"),
             executor: str = ExecutorOpt, ray_address: str = RayAddressOpt,
             device: str = DeviceOpt, workdir: Path = WorkdirOpt):
    """Evaluate planners on the first --queries queries of the query set; finished rows are skipped
    (and, with --reuse, rows a released CSV already has)."""
    _set_workdir(workdir)
    _use_device(device)
    from fsdbench.config import check_profile
    from fsdbench.data.dataset import parse_shard
    from fsdbench.evaluation.runner import EvalSpec, parse_methods, run
    from fsdbench.evaluation.store import record_last_store
    from fsdbench.geometry.validity import CHECKERS
    from fsdbench.registry import parse_env_list

    check_profile(profile)
    if setting not in ("train", "extra", "both"):
        raise UserError(f"unknown setting '{setting}'; valid: train, extra, both")
    if checker not in CHECKERS:
        raise UserError(f"unknown checker '{checker}'; valid: {', '.join(CHECKERS)}")
    if queries < 1 or samples < 1 or any(n < 3 for n in N):
        raise UserError("--queries and --samples must be >= 1 and every --N >= 3")
    from fsdbench.evaluation.queries import check_query_set

    check_query_set(query_set)
    if stream not in ("eval", "val"):
        raise UserError(f"unknown query stream '{stream}'; valid: eval, val")
    spec = EvalSpec(parse_env_list(env), parse_methods(methods),
                    ["train", "extra"] if setting == "both" else [setting], list(N), queries, samples, seed,
                    parse_shard(shard), profile, checker, query_set=query_set, stream=stream,
                    reuse=None if reuse is None else str(reuse))
    console = _console()
    if store is None and stream == "val":
        from fsdbench.runtime import workdir as wd

        store = wd() / "store-val"
    st = _store(store)
    out = run(spec, st, console=console, executor=_executor(executor, ray_address))
    if not (out["written"] or out["skipped"] or out["reused"]) and out["notes"]:  # e.g. the one planner has no model
        more = f" (and {len(out['notes']) - 1} more cells)" if len(out["notes"]) > 1 else ""
        raise UserError(f"nothing to evaluate: {out['notes'][0]}{more}")
    if stream == "eval":  # `table` reads eval-stream stores; a val store is compared with `paired --store`
        record_last_store(st.root)
    for note in out["notes"]:
        console.print(f"[yellow]note:[/] {note}")
    n = st.consolidate(st.root / "rows.csv")
    reused = f", {out['reused']} copied from {reuse}" if reuse is not None else ""
    console.print(f"{out['written']} rows written, {out['skipped']} already present{reused}; store {st.root} "
                  f"({n} rows)")


@app.command()
def merge(into: Path = typer.Option(Path("results/per_query.csv"), "--into", help="consolidated per-query CSV"),
          store: Path = typer.Option(None, "--store", help="results store (default <workdir>/store)"),
          workdir: Path = WorkdirOpt):
    """Merge a results store into a per-query CSV: each (env, setting, method, N) cell of the store
    replaces that cell's rows there; the other cells stay."""
    _set_workdir(workdir)
    st = _store(store)
    replaced, total = st.merge_into(into)  # a missing or empty store is a UserError there
    _console().print(f"merged {st.root} into {into}: {replaced} rows replaced, {total} rows")


@app.command()
def table(which: str = typer.Option("all", "--which",
                                    help="benchmark | ablation | all | compare (one line per Table I cell, "
                                         "next to the paper's, Markdown)"),
          fmt: str = typer.Option("md", "--format", help="md | csv | latex"),
          vs_paper: bool = typer.Option(True, "--vs-paper/--ours-only",
                                        help="the paper's figure and the difference next to ours"),
          include_probes: bool = typer.Option(False, "--include-probes",
                                              help="also the probe models (`train --probe NAME`), in a block "
                                                   "of their own"),
          out: Path = typer.Option(None, "--out"),
          store: Path = typer.Option(None, "--store", help="results store, or a per-query CSV such as "
                                     "results/per_query.csv (default: the store the last eval or reproduce "
                                     "wrote here, else <workdir>/store, else results/per_query.csv)"),
          profile: str = typer.Option(None, "--profile",
                                      help="the store `fsdbench reproduce --profile P` writes"),
          queries: int = typer.Option(None, "--queries",
                                      help="use only the first Q queries of the set (same queries in every cell)"),
          query_set: str = QuerySetOpt,
          endpoint_clearance: float = typer.Option(
              None, "--endpoint-clearance",
              help="instead: each cell's valid rate split by whether both endpoints of a query lie more "
                   "than c beyond the collision radius ('far') or not ('near')"),
          workdir: Path = WorkdirOpt):
    """Table I (benchmark) and Table II (ablation) from a results store."""
    _set_workdir(workdir)
    if which not in ("benchmark", "ablation", "all", "compare"):
        raise UserError(f"unknown table '{which}'; valid: benchmark, ablation, all, compare")
    if fmt not in ("md", "csv", "latex"):
        raise UserError(f"unknown format '{fmt}'; valid: md, csv, latex")
    if queries is not None and queries < 1:
        raise UserError(f"--queries must be at least 1, got {queries}")
    if endpoint_clearance is not None and not 0.0 <= endpoint_clearance <= 0.5:
        raise UserError(f"--endpoint-clearance must lie in [0, 0.5], got {endpoint_clearance}")
    if profile is not None:
        from fsdbench.config import check_profile

        check_profile(profile)
    from fsdbench.evaluation.tables import (
        QUERY_SET_NOTES,
        endpoint_clearance_split,
        mixed_cells,
        probe_rows,
        render,
        select_queries,
        to_markdown,
    )

    rows, source = _store_rows(store, profile)
    typer.echo(f"store: {source}", err=True)  # stderr, so the table on stdout stays clean
    rows = select_queries(rows, query_set, queries)
    for line in mixed_cells(rows):
        typer.echo(f"warning: {line}; re-run `fsdbench eval` for that cell", err=True)
    probes = probe_rows(rows)
    if len(probes) and not include_probes:
        names = sorted(set(probes.method))
        typer.echo(f"note: {len(probes)} rows of {len(names)} probe model(s) not shown ({', '.join(names[:4])}"
                   f"{', ...' if len(names) > 4 else ''}); --include-probes shows them", err=True)
    if endpoint_clearance is not None:
        if not len(rows):
            raise UserError("the results store is empty; run `fsdbench eval` first")
        split = endpoint_clearance_split(rows, endpoint_clearance)
        text = split.to_csv(index=False) if fmt == "csv" else to_markdown(split)
    else:
        text = render(rows, which, fmt, vs_paper, note=QUERY_SET_NOTES[query_set], include_probes=include_probes)
    if out:
        from fsdbench.data.storage import atomic_write_bytes

        atomic_write_bytes(out, text.encode())
        _console().print(f"wrote {out}")
    else:
        typer.echo(text)


@app.command()
def paired(a: str = typer.Argument(..., help="method A (a planner, or planner@tag)"),
           b: str = typer.Argument(..., help="method B"),
           env: str = typer.Option(..., "--env"), setting: str = typer.Option("train", "--setting"),
           N: int = typer.Option(64, "--N"),
           store: Path = typer.Option(None, "--store", help="results store or per-query CSV (default: as `table`)"),
           query_set: str = QuerySetOpt, workdir: Path = WorkdirOpt):
    """B's valid rate minus A's on the queries both ran in one cell, with a 95 % bootstrap interval
    of the per-query differences (e.g. two settings on the validation stream, `eval --stream val`)."""
    _set_workdir(workdir)
    from fsdbench.env import check_setting
    from fsdbench.evaluation.tables import paired_difference, select_queries

    check_setting(setting)
    rows, source = _store_rows(store)
    typer.echo(f"store: {source}", err=True)
    rows = select_queries(rows, query_set)
    if not len(rows):
        raise UserError(f"the results store {source} is empty")
    r = paired_difference(rows, env, a, b, setting, N)
    typer.echo(f"{env} {setting} N={N}, {r['queries']} shared queries: {a} {r['a']:.1f} %, {b} {r['b']:.1f} %; "
               f"{b} - {a} = {r['difference']:+.1f} points [{r['lo']:+.1f}, {r['hi']:+.1f}]")


@app.command()
def reproduce(profile: str = typer.Option("cpu", "--profile", help="smoke | cpu | paper"),
              env: str = typer.Option("all", "--env"),
              methods: str = typer.Option(None, "--methods", help="restrict Table I methods (comma-separated)"),
              out: Path = typer.Option(None, "--out", help="default: results/ (cpu, paper) or <workdir>/results-smoke"),
              workers: int = typer.Option(1, "--workers"),
              from_shipped: bool = typer.Option(False, "--from-shipped/--retrain",
                                                help="evaluate the shipped models (results/models/), no datasets "
                                                     "or training; --retrain (default) builds and trains first"),
              yes: bool = typer.Option(False, "--yes", help="run the paper profile on a CPU after its estimate"),
              device: str = DeviceOpt, workdir: Path = WorkdirOpt):
    """Run every stage (datasets, trainings, evaluations, tables, figures); finished stages are skipped."""
    _set_workdir(workdir)
    _use_device(device)
    from fsdbench import reproduce as rep
    from fsdbench.registry import parse_env_list
    from fsdbench.runtime import workdir as wd

    envs_ = parse_env_list(env)
    out = out or (wd() / "results-smoke" if profile == "smoke" else Path("results"))
    rep.run(profile, envs_, out, _console(), methods=methods.split(",") if methods else None, workers=workers,
            from_shipped=from_shipped, yes=yes)


@app.command()
def plot(what: str = typer.Argument("all", help="cross-resolution | samples | ablation | curves | compute | all"),
         env: str = typer.Option("dense2d", "--env"), method: str = typer.Option("fsdmp", "--method"),
         out: Path = typer.Option(Path("results/figures"), "--out", help="output folder"),
         store: Path = typer.Option(None, "--store"), samples: int = typer.Option(20, "--samples"),
         n_queries: int = typer.Option(None, "--queries", help="ablation: only the first Q queries of the set"),
         query_set: str = QuerySetOpt,
         workdir: Path = WorkdirOpt):
    """Figures: cross-resolution samples, per-environment samples, ablation valid-vs-N, learning curves,
    valid rate against training compute (`compute`: the matched-compute planners' training logs)."""
    _set_workdir(workdir)
    import json as _json

    from fsdbench.evaluation import plots, queries
    from fsdbench.learned import model_dir, print_model_origin
    from fsdbench.registry import MODEL_TAG_SEP, get_env, get_method_class, make_planner, split_method

    valid = ("cross-resolution", "samples", "ablation", "curves", "compute", "all")
    if what not in valid:
        raise UserError(f"unknown figure '{what}'; valid: {', '.join(valid)}")
    out.mkdir(parents=True, exist_ok=True)
    console = _console()
    e = get_env(env)
    if what in ("cross-resolution", "all") and e.robot.dof == 2:
        s, g = queries.load(e, "eval", 1)
        planner = make_planner(method, e)
        print_model_origin(console, planner)
        fig = plots.cross_resolution_figure(planner, e, "extra", s[0], g[0], samples=samples)
        fig.savefig(out / f"cross_resolution_{env}.png", dpi=110)
        console.print(f"wrote {out / f'cross_resolution_{env}.png'}")
    if what in ("samples", "all"):
        from fsdbench.planner import Problem

        s, g = queries.load(e, "eval", 1)
        planner = make_planner(method, e)
        print_model_origin(console, planner)
        trajs = planner.plan(Problem(e, "train", s[0], g[0]), samples, 64)
        plots.environment_figure(e, "train", trajs=trajs, title=f"{method} on {env}, query 0").savefig(
            out / f"samples_{method}_{env}.png", dpi=110)
        console.print(f"wrote {out / f'samples_{method}_{env}.png'}")
    if what in ("ablation", "all"):
        from fsdbench.evaluation.tables import (
            ABL_METHODS,
            METHOD_TITLES,
            ablation_rows,
            select_queries,
            valid_rate_curve,
        )

        rows = ablation_rows(select_queries(_store_rows(store)[0], query_set, n_queries))
        if len(rows):
            curves = {METHOD_TITLES[m]: valid_rate_curve(rows, env, m) for m in ABL_METHODS}
            plots.valid_vs_N_figure(curves, f"{env}: valid rate vs N (prior only)").savefig(
                out / f"ablation_{env}.png", dpi=110)
            console.print(f"wrote {out / f'ablation_{env}.png'}")
    if what in ("curves", "all"):
        # several methods (`--method fsdmp,mpd-spline`) share one figure: quality against training time
        methods = [m for m in method.split(",") if m]
        logs = {}
        for m in methods:
            get_method_class(m)  # an unknown name is a clear error, not a silently missing line
            base, tag = split_method(m)
            log = model_dir(base, env, tag) / "log.jsonl"
            if log.exists():
                logs[f"{m} {env}"] = [_json.loads(x) for x in log.read_text().splitlines() if x.strip()]
            elif len(methods) > 1:
                raise UserError(f"no training log for {m} on {env} ({log}); run `fsdbench train {base} --env {env} "
                                + ("--set ... " if tag else "") + "--eval-every K` first")
        if logs:
            name = f"learning_curve_{'_vs_'.join(methods)}_{env}.png".replace(MODEL_TAG_SEP, "_")
            plots.learning_curve_figure(logs).savefig(out / name, dpi=110, bbox_inches="tight")
            console.print(f"wrote {out / name}")
    if what in ("compute", "all"):
        _compute_figure(e, method, out, console, required=what == "compute")


def _compute_figure(env, method: str, out: Path, console, required: bool = True) -> None:
    """Per environment: every matched-compute planner's validation valid rate at N=64 against its
    training FLOPs and minutes (its log.jsonl), the planners that train nothing as lines (their rows
    on the same validation queries in <workdir>/store-val). Without any training log: an error when
    the figure was asked for by name (`required`), else a note."""
    import json as _json

    from fsdbench.evaluation import plots
    from fsdbench.evaluation.curves import VAL_QUERIES, VAL_SAMPLES
    from fsdbench.evaluation.store import ResultStore
    from fsdbench.evaluation.tables import COMPUTE_METHODS, COMPUTE_REFERENCES
    from fsdbench.learned import model_dir
    from fsdbench.registry import get_method_class, split_method
    from fsdbench.runtime import workdir as wd

    methods = COMPUTE_METHODS if method == "fsdmp" else tuple(m for m in method.split(",") if m)
    curves = {}
    for m in methods:
        get_method_class(m)  # an unknown name is a clear error
        base, tag = split_method(m)
        log = model_dir(base, env.name, tag) / "log.jsonl"
        if log.exists():
            curves[m] = plots.compute_curve([_json.loads(x) for x in log.read_text().splitlines() if x.strip()])
    if not any(curves.values()):
        message = (f"no training log with valid rates for {', '.join(methods)} on {env.name}; run "
                   f"`fsdbench train <method> --env {env.name} --eval-every K` first")
        if required:
            raise UserError(message)
        console.print(f"no compute figure: {message}")
        return
    rows = ResultStore(wd() / "store-val").rows()
    references = {}
    for m in COMPUTE_REFERENCES:
        got = rows[(rows.env == env.name) & (rows.method == m) & (rows.setting == "train") & (rows.N == 64)
                   & (rows["query"] < VAL_QUERIES)] if len(rows) else rows
        if len(got) == VAL_QUERIES:
            references[m] = 100 * got.valid.mean()
        else:
            console.print(f"[yellow]no {m} line: run `fsdbench eval --env {env.name} --methods {m} --stream val "
                          f"--query-set dataset --queries {VAL_QUERIES} --samples {VAL_SAMPLES} --N 64 "
                          f"--setting train`[/]")
    path = out / f"compute_{env.name}.png"
    plots.compute_figure(curves, references, f"{env.name}: validation valid rate at N=64 against training "
                         f"compute ({VAL_QUERIES} queries × {VAL_SAMPLES} samples, prior only)").savefig(
        path, dpi=110, bbox_inches="tight")
    console.print(f"wrote {path}")


@app.command()
def bench(methods: str = typer.Option("all", "--methods"), out: Path = typer.Option(Path("results"), "--out"),
          env: str = typer.Option("simple2d", "--env", help="point-mass environment for planning times"),
          only: str = typer.Option("all", "--only", help="all | sections among checker,training,planning,dataset"),
          device: str = DeviceOpt, workdir: Path = WorkdirOpt):
    """Speed: checker throughput, training step time and GFLOP/s, planning time vs N -> results/perf.md."""
    _set_workdir(workdir)
    _use_device(device)
    from fsdbench.evaluation import bench as bench_mod
    from fsdbench.registry import planner_names

    sections = bench_mod.SECTIONS if only == "all" else tuple(only.split(","))
    bad = [s for s in sections if s not in bench_mod.SECTIONS]
    if bad:
        raise UserError(f"unknown bench section '{bad[0]}'; valid: all, {', '.join(bench_mod.SECTIONS)}")
    ms = [m for m in planner_names() if m != "linear"] if methods == "all" else methods.split(",")
    path = bench_mod.run(out, ms, env, console=_console(), only=sections)
    _console().print(f"wrote {path}")


@app.command()
def demo():
    """The Quickstart job at its smallest profile (what `make demo` runs)."""
    from fsdbench import demo as demo_mod

    demo_mod.run(_console())


#: options of `fsdbench eval` that take several space-separated values (`--N 64 1024`)
MULTI_VALUE_OPTIONS = {"eval": ("--N",)}


def expand_multi_values(argv: list[str]) -> list[str]:
    """`eval --N 64 1024` → `eval --N 64 --N 1024` (Click options take one value per occurrence)."""
    command = next((a for a in argv if not a.startswith("-")), None)
    options = MULTI_VALUE_OPTIONS.get(command, ())
    out, current = [], None
    for a in argv:
        if a in options:
            current = a
        elif current and not a.startswith("-") and out and out[-1] != current:
            out.append(current)  # a further value of the same option
        elif a.startswith("-"):
            current = None
        out.append(a)
    return out


def main():
    """Entry point: user mistakes become one line on stderr and exit code 2, never a traceback.
    Usage errors (unknown option, missing argument) are reported by Typer with exit code 2."""
    try:
        app(args=expand_multi_values(sys.argv[1:]))
    except UserError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
