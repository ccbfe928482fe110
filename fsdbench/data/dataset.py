"""Expert datasets: OMPL RRTConnect paths refined by GPMP (GTSAM), one file per context.

Layout under <workdir>/datasets/<env>-<profile>-s<seed>-<key>/ :
  dataset.json            config, environment, package versions, commit (written on every build)
  contexts/ctx_00042.npz  one context: trajs [k, 64, dof] float32, vels [k, 64, dof] float32,
                          start [dof], goal [dof] float64, and a JSON record (counts, timings, sha256)
Each context depends only on (config, seed, context id), so shards, worker counts and interrupted
runs all produce the same files; reading a dataset merges whatever contexts are present.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from fsdbench.config import DatasetConfig
from fsdbench.data.storage import load_arrays, save_arrays, write_json
from fsdbench.errors import CorruptArtifact, UserError

DATASET_FORMAT = 1


def parse_shard(spec: str | None) -> tuple[int, int]:
    """'i/n' (1-based) -> (i, n); None -> (1, 1)."""
    if spec is None:
        return 1, 1
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError:
        raise UserError(f"--shard must look like i/n (e.g. 2/4), got '{spec}'") from None
    if n < 1 or not 1 <= i <= n:
        raise UserError(f"--shard {spec}: need 1 <= i <= n")
    return i, n


def config_key(cfg: DatasetConfig) -> str:
    """Hash of everything that determines a context's content (not the number of contexts)."""
    d = asdict(cfg)
    d.pop("contexts")
    # added later: datasets built before them keep their key
    for key in ("clearance", "gpmp_clearance", "rrt_simplify", "gpmp_sigma_gp", "gpmp_relative_tol"):
        if d.get(key) is None or d.get(key) is False:  # not `in (None, False)`: 0.0 == False
            d.pop(key)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:8]


def dataset_dir(env_name: str, cfg: DatasetConfig, root: Path | None = None) -> Path:
    from fsdbench.runtime import workdir

    root = root or workdir()
    return root / "datasets" / f"{env_name}-{cfg.profile}-s{cfg.seed}-{config_key(cfg)}"


def context_seed(seed: int, ctx: int) -> int:
    return int.from_bytes(hashlib.sha256(f"fsdbench-dataset:{seed}:{ctx}".encode()).digest()[:4], "little")


def sample_start_goal(checker, robot, rng: np.random.Generator, tries: int,
                      threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Uniform collision-free start and goal (checker carries the cutoff margin), farther apart
    than `threshold`. Raises UserError after `tries` candidate pairs."""
    batch = 256
    done = 0
    while done < tries:
        m = min(batch, tries - done)
        qs = robot.sample_uniform(2 * m, rng)
        ok = checker.configs_valid(qs)
        a, b = qs[:m], qs[m:]
        good = ok[:m] & ok[m:] & (np.linalg.norm(a - b, axis=1) > threshold)
        if good.any():
            i = int(np.argmax(good))
            return a[i], b[i]
        done += m
    raise UserError(f"no collision-free start-goal pair farther apart than {threshold} in {tries} tries")


def _state_checker(env, setting: str, margin: float, fallback):
    try:
        from fsdbench.geometry.fcl_checker import FCLChecker

        return FCLChecker(env, setting, margin=margin).is_valid
    except ImportError:  # pragma: no cover - the FCL mirror is part of the package
        return lambda q: bool(fallback.configs_valid(q[None])[0])


def generate_context(env_name: str, cfg: DatasetConfig, ctx: int) -> dict:
    """Build one context (start-goal pair, RRTConnect x per_context, GPMP, validity filter)."""
    from fsdbench import gpmp
    from fsdbench.data.ompl_rrt import RRTConnectPlanner, seed_ompl
    from fsdbench.data.resample import path_to_trajectory
    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.registry import get_env
    from fsdbench.runtime import torch_setup

    seed = context_seed(cfg.seed, ctx)
    seed_ompl(seed)  # must precede every OMPL object of this process
    torch_setup()
    env = get_env(env_name)
    robot = env.robot
    rng = np.random.default_rng(seed)
    timings = {}

    t = time.perf_counter()
    # the cutoff of start/goal and RRT, and that of the GPMP hinge (by default the same)
    clearance = robot.dataset_cutoff if cfg.clearance is None else cfg.clearance
    hinge_clearance = clearance if cfg.gpmp_clearance is None else cfg.gpmp_clearance
    cutoff = ValidityChecker(env, "train", margin=clearance)
    q_start, q_goal = sample_start_goal(cutoff, robot, rng, cfg.start_goal_tries, robot.start_goal_threshold)
    timings["start_goal"] = time.perf_counter() - t

    t = time.perf_counter()
    rrt = RRTConnectPlanner(robot.q_lower, robot.q_upper,
                            _state_checker(env, "train", clearance, cutoff),
                            cutoff.segment_valid, cfg.rrt_range)
    inits, rrt_failures, rrt_capped, rrt_seconds = [], 0, 0, []
    for _ in range(cfg.per_context):
        res = rrt.solve(q_start, q_goal, cfg.rrt_max_iterations, cfg.rrt_time_limit,
                        simplify="shortcut" if cfg.rrt_simplify else None)
        rrt_seconds.append(res.seconds)
        rrt_capped += res.capped
        if res.path is None:
            rrt_failures += 1  # as MPD: a failed run starts GPMP from the straight line
            res_path = np.stack([q_start, q_goal])
        else:
            res_path = res.path
        inits.append(path_to_trajectory(res_path, cfg.n_support))
    timings["rrt"] = time.perf_counter() - t

    t = time.perf_counter()
    tuned = {k: v for k, v in (("sigma_gp", cfg.gpmp_sigma_gp), ("relative_error_tol", cfg.gpmp_relative_tol))
             if v is not None}
    gcfg = gpmp.GPMPConfig.for_robot(robot.name, n_support=cfg.n_support, max_iters=cfg.gpmp_max_iters,
                                     obst_eps=hinge_clearance, **tuned)
    results = [gpmp.optimize(env, "train", q_start, q_goal, init, gcfg) for init in inits]
    pos = np.stack([r.positions for r in results])
    vel = np.stack([r.velocities for r in results])
    pos[:, 0], pos[:, -1] = q_start, q_goal
    timings["gpmp"] = time.perf_counter() - t

    t = time.perf_counter()
    valid = ValidityChecker(env, "train").check(pos).valid
    timings["check"] = time.perf_counter() - t
    arrays = {
        "trajs": pos[valid].astype(np.float32),
        "vels": vel[valid].astype(np.float32),
        "start": q_start,
        "goal": q_goal,
    }
    meta = {
        "context": ctx, "seed": seed, "generated": cfg.per_context, "rrt_failures": rrt_failures,
        "rrt_capped": rrt_capped,
        "gpmp_failures": int((~valid).sum()), "kept": int(valid.sum()), "timings": timings,
        "rrt_seconds": rrt_seconds, "gpmp_iterations": [int(r.iterations) for r in results],
    }
    return {"arrays": arrays, "meta": meta}


def _worker(job) -> dict:
    """A local pool's job: one context, generated and written."""
    return _save(job, _generate(job))


def context_path(root: Path, ctx: int) -> Path:
    return root / "contexts" / f"ctx_{ctx:05d}.npz"


def pending_contexts(root: Path, cfg: DatasetConfig, shard: tuple[int, int], report=None) -> list[int]:
    """Contexts of this shard that still need work; corrupt files are reported and scheduled."""
    i, n = shard
    todo = []
    for ctx in range(cfg.contexts):
        if ctx % n != i - 1:
            continue
        p = context_path(root, ctx)
        if p.exists():
            try:
                load_arrays(p)
                continue
            except CorruptArtifact as exc:
                if report:
                    report(f"[yellow]corrupt context file, regenerating:[/] {exc}")
                p.unlink()
        todo.append(ctx)
    return todo


def _generate(job) -> dict:
    """A context's arrays and record, made in a process of its own (an executor's task)."""
    env_name, cfg, ctx, _ = job
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from fsdbench.runtime import torch_setup

    torch_setup().set_num_threads(1)
    return generate_context(env_name, cfg, ctx)


def build(env_name: str, cfg: DatasetConfig, workers: int = 1, shard: str | None = None,
          console=None, progress: bool = True, executor=None) -> Path:
    """Generate (or resume) a dataset. Each context runs in a fresh process (OMPL seeding): a
    worker of a local pool, or with a Ray `executor` (`fsdbench.executors`) a task in a worker
    process of its own, whose arrays this process writes."""
    import multiprocessing as mp

    from fsdbench.registry import get_env
    from fsdbench.runtime import git_commit, package_versions

    env = get_env(env_name)
    sh = parse_shard(shard)
    if workers < 1:
        raise UserError("--workers must be at least 1")
    root = dataset_dir(env_name, cfg)
    try:
        (root / "contexts").mkdir(parents=True, exist_ok=True)
        probe = root / ".write-test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as exc:
        raise UserError(f"cannot write the dataset directory {root}: {exc.strerror}") from None
    write_json(root / "dataset.json", {
        "format": DATASET_FORMAT, "env": env_name, "setting": "train", "robot": env.robot_name,
        "config": asdict(cfg), "key": config_key(cfg), "commit": git_commit(),
        "versions": package_versions(), "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    })
    say = console.print if console else (lambda *a: None)
    todo = pending_contexts(root, cfg, sh, report=say)
    total = len([c for c in range(cfg.contexts) if c % sh[1] == sh[0] - 1])
    say(f"dataset {root.name}: {total - len(todo)}/{total} contexts done, {len(todo)} to build "
        f"(shard {sh[0]}/{sh[1]}, {workers} worker(s))")
    if not todo:
        return root
    # Contexts run in processes forked from a clean fork server (no OpenMP pool, no OMPL RNG yet),
    # which preloads the heavy modules so that each fresh child starts in milliseconds.
    jobs = [(env_name, cfg, c, str(context_path(root, c))) for c in todo]
    ctx_mp = mp.get_context("forkserver")
    ctx_mp.set_forkserver_preload(["fsdbench.data.dataset", "fsdbench.gpmp", "fsdbench.data.ompl_rrt",
                                   "fsdbench.geometry.fcl_checker", "torch", "pytorch_kinematics",
                                   "gtsam", "fcl", "ompl.geometric", "envs", "scipy.interpolate"])
    kept = generated = 0
    from fsdbench.runtime import progress_bar

    t0 = time.perf_counter()
    with _sigterm_as_interrupt(), progress_bar(console, progress, "{task.fields[kept]} kept",
                                               "{task.fields[rate]}", every_unit=True) as bar, \
            contextlib.ExitStack() as stack:
        task = bar.add_task(f"{env_name} contexts", total=len(jobs), kept="0/0", rate="")
        if executor is not None and executor.name != "local":
            metas = (_save(job, out) for job, out in executor.map_unordered(_generate, jobs, fresh_process=True))
        else:
            pool = stack.enter_context(ctx_mp.Pool(workers, maxtasksperchild=1, initializer=_exit_with_parent,
                                                   initargs=(os.getpid(),)))
            metas = pool.imap_unordered(_worker, jobs)
        for meta in metas:
            kept += meta["kept"]
            generated += meta["generated"]
            el = time.perf_counter() - t0
            bar.update(task, advance=1, kept=f"{kept}/{generated}",
                       rate=f"{generated / el * 60:.0f} traj/min")
    return root


def _save(job, out: dict) -> dict:
    save_arrays(Path(job[3]), out["arrays"], out["meta"])
    return out["meta"]


def _parent_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    try:  # an exited but unreaped parent still answers kill(0)
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return False


def _exit_with_parent(parent_pid: int) -> None:
    """Pool initializer: a worker ends itself once the building process is gone. Terminating the
    pool cannot reach a worker the fork server is still handing over (maxtasksperchild=1 keeps
    replacing them), and such a worker would otherwise wait on the task queue forever."""

    def watch() -> None:
        while not _parent_gone(parent_pid):
            time.sleep(0.25)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM raises KeyboardInterrupt while the pool runs, so leaving the `with Pool` block
    terminates the workers (the default handler would end the parent and orphan them)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@dataclass
class Dataset:
    root: Path
    info: dict
    trajs: np.ndarray  # [n, 64, dof] float32
    vels: np.ndarray
    start: np.ndarray  # [n, dof] per trajectory
    goal: np.ndarray
    context: np.ndarray  # [n] context id
    contexts: list[dict]  # per-context metadata
    #: the id of a dataset merged from two (`merged`); empty: computed from this one's contents
    merged_id: str = ""

    @property
    def env_name(self) -> str:
        return self.info["env"]

    @property
    def id(self) -> str:
        return self.merged_id or f"{self.root.name}:{len(self.contexts)}ctx:{len(self.trajs)}traj"

    def merged(self, extra: Dataset) -> Dataset:
        """This dataset followed by `extra` (a distilled dataset), whose context ids are moved past
        this one's so that contexts stay distinct (the validation split holds out whole contexts).
        Its id is `<this id>+<extra id>`, so `contexts_in_id` still names this one's contexts."""
        if extra.env_name != self.env_name:
            raise UserError(f"extra data {extra.root.name} is for {extra.env_name}, not {self.env_name}")
        offset = int(self.context.max()) + 1 if len(self.context) else 0
        return replace(self, trajs=np.concatenate([self.trajs, extra.trajs]),
                       vels=np.concatenate([self.vels, extra.vels]), start=np.concatenate([self.start, extra.start]),
                       goal=np.concatenate([self.goal, extra.goal]),
                       context=np.concatenate([self.context, extra.context + offset]),
                       contexts=self.contexts + [{**c, "context": c["context"] + offset} for c in extra.contexts],
                       merged_id=f"{self.id}+{extra.id}")

    @staticmethod
    def contexts_in_id(dataset_id: str) -> int:
        """The number of contexts an `id` names (a `--contexts K` run's data are the first K)."""
        return int(dataset_id.split(":")[1].removesuffix("ctx"))

    @staticmethod
    def extra_in_id(dataset_id: str) -> str | None:
        """The id of the extra (distilled) data a merged `id` names, None for an unmerged one."""
        return dataset_id.split("+", 1)[1] if "+" in dataset_id else None

    def at_resolution(self, n: int) -> np.ndarray:
        """Trajectories resampled to n waypoints by the dataset's cubic interpolant."""
        from fsdbench.data.resample import resample

        return resample(self.trajs, n).astype(np.float32)

    def first_contexts(self, k: int) -> Dataset:
        """The dataset restricted to its k lowest context ids (data-scaling runs: with the same seed,
        a dataset built with more contexts contains the smaller one)."""
        if self.merged_id:
            raise ValueError("select an expert dataset's contexts before merging extra data into it")
        ids = sorted(c["context"] for c in self.contexts)
        if not 1 <= k <= len(ids):
            raise UserError(f"--contexts must be between 1 and {len(ids)} (the contexts in {self.root.name}), got {k}")
        rows = np.isin(self.context, ids[:k])
        return replace(self, trajs=self.trajs[rows], vels=self.vels[rows], start=self.start[rows],
                       goal=self.goal[rows], context=self.context[rows],
                       contexts=[c for c in self.contexts if c["context"] <= ids[k - 1]])

    def stats(self) -> dict:
        gen = sum(c["generated"] for c in self.contexts)
        kept = sum(c["kept"] for c in self.contexts)
        lengths = np.linalg.norm(np.diff(self.trajs.astype(np.float64), axis=1), axis=-1).sum(axis=1)
        tim = {}
        for c in self.contexts:
            for k, v in c["timings"].items():
                tim[k] = tim.get(k, 0.0) + v
        return {
            "contexts": len(self.contexts), "generated": gen, "kept": kept,
            "kept_fraction": kept / gen if gen else 0.0,
            "rrt_failures": sum(c["rrt_failures"] for c in self.contexts),
            "gpmp_failures": sum(c["gpmp_failures"] for c in self.contexts),
            # runs the wall-clock cap stopped (contexts written before it was recorded count 0)
            "rrt_capped": sum(c.get("rrt_capped", 0) for c in self.contexts),
            "path_length_mean": float(lengths.mean()) if len(lengths) else float("nan"),
            "path_length_std": float(lengths.std()) if len(lengths) else float("nan"),
            "path_length_min": float(lengths.min()) if len(lengths) else float("nan"),
            "path_length_max": float(lengths.max()) if len(lengths) else float("nan"),
            "timings_total_s": tim,
            "bytes_on_disk": sum(p.stat().st_size for p in (self.root / "contexts").glob("*.npz")),
        }

    def shape_stats(self) -> dict:
        """How hard the paths are to learn, in numbers comparable across robots (medians over paths
        or contexts; τ ∈ [0, 1] along each path):
        - `length_ratio`: path length over the straight start-goal distance;
        - `accel_energy`: ∫ ‖d²q/dτ²‖² dτ (finite differences on the stored waypoints);
        - `excursion`: the largest joint's travel beyond the start-goal interval, max_j (range_j −
          |q_goal,j − q_start,j|), in the robot's units;
        - `context_spread`: per context, the mean RMS distance between its paths (how many routes);
        - `straight_line_valid`: the share of contexts whose straight start-goal line the exact
          checker accepts (train setting)."""
        from fsdbench.geometry.validity import ValidityChecker
        from fsdbench.registry import get_env

        x = self.trajs.astype(np.float64)
        if not len(x):
            return {}
        n = x.shape[1]
        length = np.linalg.norm(np.diff(x, axis=1), axis=-1).sum(axis=1)
        straight = np.linalg.norm(x[:, -1] - x[:, 0], axis=-1)
        acc = (x[:, 2:] - 2 * x[:, 1:-1] + x[:, :-2]) * (n - 1) ** 2
        energy = (acc ** 2).sum(axis=-1).sum(axis=1) / (n - 1)
        excursion = (x.max(axis=1) - x.min(axis=1) - np.abs(x[:, -1] - x[:, 0])).max(axis=-1)
        spreads, firsts = [], []
        for c in np.unique(self.context):
            paths = x[self.context == c]
            firsts.append(int(np.flatnonzero(self.context == c)[0]))
            if len(paths) > 1:
                d = np.sqrt(((paths[:, None] - paths[None]) ** 2).sum(-1).mean(-1))
                spreads.append(d[np.triu_indices(len(paths), 1)].mean())
        lines = np.linspace(self.start[firsts], self.goal[firsts], 64, axis=1)
        checker = ValidityChecker(get_env(self.env_name), "train")
        return {"length_ratio": float(np.median(length / np.maximum(straight, 1e-9))),
                "accel_energy": float(np.median(energy)), "excursion": float(np.median(excursion)),
                "context_spread": float(np.median(spreads)) if spreads else float("nan"),
                "straight_line_valid": float(checker.check(lines).valid.mean())}


def load(root: Path) -> Dataset:
    """Merge every context file present (all shards). Corrupt files raise CorruptArtifact."""
    info_path = root / "dataset.json"
    if not info_path.exists():
        raise UserError(f"{root} is not a dataset (no dataset.json)")
    info = json.loads(info_path.read_text())
    files = sorted((root / "contexts").glob("ctx_*.npz"))
    trajs, vels, start, goal, context, metas = [], [], [], [], [], []
    for f in files:
        try:
            arrays, meta = load_arrays(f)
        except CorruptArtifact as exc:
            again = (f"fsdbench distill --env {info['env']} --teacher {info['teacher']}` with its options"
                     if info.get("kind") == "distilled" else
                     f"fsdbench dataset --env {info['env']} --profile {info['config']['profile']}`")
            raise CorruptArtifact(f"{exc}; re-run `{again} to regenerate it") from None
        k = len(arrays["trajs"])
        trajs.append(arrays["trajs"])
        vels.append(arrays["vels"])
        start.append(np.repeat(arrays["start"][None], k, 0))
        goal.append(np.repeat(arrays["goal"][None], k, 0))
        context.append(np.full(k, meta["context"]))
        metas.append(meta)
    if not metas:
        raise UserError(f"dataset {root.name} has no finished contexts yet")
    dof = trajs[0].shape[-1]

    def cat(xs, shape):
        xs = [x for x in xs if len(x)]
        return np.concatenate(xs) if xs else np.zeros((0, *shape))

    n = trajs[0].shape[1]
    return Dataset(root, info, cat(trajs, (n, dof)).astype(np.float32), cat(vels, (n, dof)).astype(np.float32),
                   cat(start, (dof,)), cat(goal, (dof,)), cat(context, ()).astype(np.int64), metas)


def find(env_name: str, profile: str | None = None) -> Path:
    """The dataset directory for an environment (and profile): the one with most contexts."""
    from fsdbench.runtime import workdir

    base = workdir() / "datasets"
    pattern = f"{env_name}-{profile}-*" if profile else f"{env_name}-*"
    cands = [p for p in base.glob(pattern) if (p / "dataset.json").exists()]
    if not cands:
        prof = f" --profile {profile}" if profile else ""
        raise UserError(f"no dataset for {env_name}{' (' + profile + ')' if profile else ''}; "
                        f"run `fsdbench dataset --env {env_name}{prof}` first")
    return max(cands, key=lambda p: len(list((p / "contexts").glob("ctx_*.npz"))))


def export(ds: Dataset, path: Path) -> None:
    import io

    from fsdbench.data.storage import atomic_write_bytes

    buf = io.BytesIO()
    np.savez(buf, trajs=ds.trajs, start=ds.start.astype(np.float32), goal=ds.goal.astype(np.float32),
             context=ds.context, vels=ds.vels)
    atomic_write_bytes(path, buf.getvalue())
