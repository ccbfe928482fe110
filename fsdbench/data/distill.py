"""Distilled datasets: a trained learned planner's guided samples on fresh start-goal pairs, kept
where the validity checker passes them, as extra training data for a prior (`fsdbench distill`,
then `fsdbench train fsdmp --extra-data DIR`).

Why: on the Panda the learned prior solves the queries whose straight joint-space line is valid
and few of the others, while guidance solves nearly all of them (docs/experiments.md). A guided
sample costs far less than an RRTConnect + GPMP expert path, so the teacher's guided samples on
new start-goal pairs, drawn as the expert dataset draws them (the same cutoff and distance
threshold, a seed stream of their own, never the validation or evaluation queries), give the prior
many more start-goal pairs to learn the route choice from.

Layout under <workdir>/distilled/<env>-<teacher>-s<seed>-<key>/ (outside datasets/, so it is never
taken for an expert dataset): dataset.json (config, teacher checkpoint, commit, versions) and
contexts/ctx_<query>.npz in the expert datasets' format (`fsdbench.data.dataset.load` reads it),
with d/dτ finite differences as velocities. A query whose samples all fail keeps an empty file, so
a resumed run skips it; queries are sampled in fixed blocks of `batch`, each with its own seed.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fsdbench.data.dataset import DATASET_FORMAT, context_path, sample_start_goal
from fsdbench.data.storage import load_arrays, save_arrays, write_json
from fsdbench.errors import CorruptArtifact, UserError


# detour pairs only, 2 samples each: chosen on warehouse's validation queries
# (docs/decisions.md: distill-defaults)
@dataclass(frozen=True)
class DistillConfig:
    queries: int = 1500  # fresh start-goal pairs tried
    samples: int = 2  # guided samples drawn per pair
    per_query: int = 2  # valid samples kept per pair (at most)
    detours_only: bool = True  # only pairs whose straight joint-space line is invalid
    batch: int = 64  # pairs sampled together (one seed per block of `batch` pairs)
    seed: int = 0
    N: int = 64  # resolution of the stored paths (that of the expert datasets)

    def check(self) -> None:
        for name in ("queries", "samples", "per_query", "batch"):
            if getattr(self, name) < 1:
                raise UserError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")


def stream_seed(tag: str, i: int) -> int:
    return int.from_bytes(hashlib.sha256(tag.format(i=i).encode()).digest()[:4], "little")


def straight_line_valid(checker, q_start: np.ndarray, q_goal: np.ndarray, N: int = 64) -> bool:
    """Whether the straight joint-space line from q_start to q_goal passes the validity checker."""
    import torch

    line = torch.as_tensor(np.linspace(q_start, q_goal, N)[None], dtype=torch.float32)
    return bool(checker.check(line).valid[0])


def fresh_pair(env, cutoff, checker, rng: np.random.Generator, detours_only: bool,
               tries: int = 10_000) -> tuple[np.ndarray, np.ndarray]:
    """A start-goal pair drawn as the expert dataset draws them (`cutoff` carries its margin); with
    `detours_only`, redrawn until the straight line between them is invalid."""
    robot = env.robot
    for _ in range(tries):
        q_s, q_g = sample_start_goal(cutoff, robot, rng, tries, robot.start_goal_threshold)
        if not detours_only or not straight_line_valid(checker, q_s, q_g):
            return q_s, q_g
    raise UserError(f"no start-goal pair with a blocked straight line in {tries} draws on {env.name}")


def guided_samples(teacher, q_start, q_goal, N: int, generator):
    """The teacher planner's guided samples [B, N, dof] for the conditions q_start, q_goal [B, dof]
    on its environment's training obstacles, endpoints exact (the batched form of `plan(..., guide=True)`)."""
    from fsdbench.diffusion.guidance import TrajectoryCost
    from fsdbench.diffusion.sampling import ddim_sample

    model = teacher.load()
    gcfg = teacher.guide_config()
    cost = TrajectoryCost.from_config(teacher.env, "train", gcfg)
    x = ddim_sample(model, q_start, q_goal, N, cost=cost, guide=gcfg, generator=generator,
                    **teacher.sampler_options())
    x[:, 0], x[:, -1] = q_start, q_goal
    return x


def distill_dir(env_name: str, teacher_spec: str, cfg: DistillConfig, checkpoint_id: str) -> Path:
    from fsdbench.runtime import workdir

    # `queries` only extends the stream; `batch` sets the blocks' noise seeds, so it is part of the
    # key unless it is the default (the key of the directories written before it was)
    d = {k: v for k, v in asdict(cfg).items()
         if k != "queries" and not (k == "batch" and v == DistillConfig.batch)}
    key = hashlib.sha256(json.dumps({**d, "teacher": checkpoint_id}, sort_keys=True).encode()).hexdigest()[:8]
    return workdir() / "distilled" / f"{env_name}-{teacher_spec.replace('@', '-')}-s{cfg.seed}-{key}"


def _done(path: Path, report) -> bool:
    if not path.exists():
        return False
    try:
        load_arrays(path)
        return True
    except CorruptArtifact as exc:
        report(f"[yellow]corrupt context file, redrawing its block:[/] {exc}")
        path.unlink()
        return False


def build(env_name: str, teacher_spec: str, cfg: DistillConfig, console=None, progress: bool = True) -> Path:
    """Draw (or resume) a distilled dataset from the teacher planner's guided samples."""
    import torch

    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.registry import get_env, make_planner
    from fsdbench.runtime import git_commit, package_versions, progress_bar, torch_setup

    cfg.check()
    torch_setup()
    env = get_env(env_name)
    teacher = make_planner(teacher_spec, env)
    if not getattr(teacher, "learned", False) or not hasattr(teacher, "guide_config"):
        raise UserError(f"--teacher must be a guided learned planner (fsdmp or a variant), got '{teacher_spec}'")
    info = teacher.checkpoint_info
    root = distill_dir(env_name, teacher_spec, cfg, info["checkpoint_id"])
    write_json(root / "dataset.json", {
        "format": DATASET_FORMAT, "env": env_name, "setting": "train", "robot": env.robot_name,
        "kind": "distilled", "config": {**asdict(cfg), "profile": "distilled"}, "teacher": teacher_spec,
        "teacher_checkpoint": info, "guide": asdict(teacher.guide_config()), "sampler": teacher.sampler_options(),
        "commit": git_commit(), "versions": package_versions(), "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    })
    say = console.print if console else (lambda *a: None)
    checker = ValidityChecker(env, "train")
    cutoff = ValidityChecker(env, "train", margin=env.robot.dataset_cutoff)
    blocks = [list(range(b, min(b + cfg.batch, cfg.queries))) for b in range(0, cfg.queries, cfg.batch)]
    todo = [blk for blk in blocks if not all(_done(context_path(root, i), say) for i in blk)]
    say(f"distilled dataset {root.name}: {cfg.queries - sum(map(len, todo))}/{cfg.queries} pairs done; "
        f"teacher {teacher_spec} (step {info['step']}), {cfg.samples} guided samples per pair")
    kept = drawn = 0
    t0 = time.perf_counter()
    with progress_bar(console, progress, "{task.fields[kept]} paths kept", "{task.fields[rate]}") as bar:
        task = bar.add_task(f"{env_name} pairs", total=sum(map(len, todo)), kept=0, rate="")
        tag = f"fsdbench-distill:{env_name}:{cfg.seed}:{{i}}"
        for blk in todo:
            pairs = [fresh_pair(env, cutoff, checker, np.random.default_rng(stream_seed(tag, i)), cfg.detours_only)
                     for i in blk]
            q_s = torch.as_tensor(np.repeat([p[0] for p in pairs], cfg.samples, 0), dtype=torch.float32)
            q_g = torch.as_tensor(np.repeat([p[1] for p in pairs], cfg.samples, 0), dtype=torch.float32)
            gen = torch.Generator().manual_seed(stream_seed(f"fsdbench-distill-noise:{cfg.seed}:{{i}}", blk[0]))
            x = guided_samples(teacher, q_s, q_g, cfg.N, gen)
            valid = np.asarray(checker.check(x).valid).reshape(len(blk), cfg.samples)
            x = x.double().numpy().reshape(len(blk), cfg.samples, cfg.N, -1)
            for k, i in enumerate(blk):
                good = x[k][valid[k]][: cfg.per_query]
                good[:, 0], good[:, -1] = pairs[k]  # float32 round-off only
                save_arrays(context_path(root, i), {
                    "trajs": good.astype(np.float32),
                    "vels": np.gradient(good, 1.0 / (cfg.N - 1), axis=1).astype(np.float32),
                    "start": pairs[k][0], "goal": pairs[k][1]},
                    # the expert datasets' record fields, so `Dataset.stats` reads both; a sample the
                    # checker refuses counts where an expert path failing after GPMP does
                    {"context": i, "generated": cfg.samples, "rrt_failures": 0,
                     "gpmp_failures": int(cfg.samples - valid[k].sum()), "kept": len(good), "timings": {}})
                kept += len(good)
            drawn += len(blk)
            bar.update(task, advance=len(blk), kept=kept,
                       rate=f"{drawn / (time.perf_counter() - t0) * 60:.0f} pairs/min")
    return root


def load(path: Path):
    """A distilled dataset (a directory `build` wrote); clear errors for anything else."""
    from fsdbench.data import dataset as ds_mod

    path = Path(path)
    info_path = path / "dataset.json"
    if not info_path.exists():
        raise UserError(f"--extra-data {path}: not a dataset directory (no dataset.json); "
                        f"`fsdbench distill --env ENV --teacher fsdmp` writes one under <workdir>/distilled/")
    if json.loads(info_path.read_text()).get("kind") != "distilled":
        raise UserError(f"--extra-data {path}: not a distilled dataset (expert datasets train by --profile)")
    return ds_mod.load(path)
