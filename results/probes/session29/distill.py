"""Session 29's first form of `fsdbench distill` (fsdbench.data.distill, whose functions it uses):
guided samples of a trained FSD-MP model on fresh start-goal pairs, kept where the validity checker
passes them, written as extra contexts of a copy of the expert dataset, so that a plain
`fsdbench train fsdmp` trained on both. Its seeds differ from `fsdbench distill`'s (one noise
generator for the whole run, pairs seeded by "fsdbench-distill:<env>:<i>"); kept to regenerate the
probes of RESULTS.md item 34.

usage: FSDBENCH_HOME=WORKDIR python distill.py ENV TEACHER_SPEC SRC_DATASET_DIR OUT_WORKDIR
           N_QUERIES PER_QUERY [--detours-only] [--batch Q] [--samples S]

The teacher's workdir is FSDBENCH_HOME. OUT_WORKDIR/datasets/<SRC name> gets symlinks to the
source's context files and new files ctx_<first free id>... for the distilled contexts (resumable:
query i is context first_free + i, so a re-run skips the contexts already written).
"""

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from fsdbench.data.dataset import context_path
from fsdbench.data.distill import fresh_pair, guided_samples, stream_seed
from fsdbench.data.storage import save_arrays
from fsdbench.geometry.validity import ValidityChecker
from fsdbench.registry import get_env, make_planner
from fsdbench.runtime import torch_setup

args = sys.argv[1:]
detours_only = "--detours-only" in args
args = [a for a in args if a != "--detours-only"]


def option(name: str, default: int) -> int:
    global args
    if name in args:
        i = args.index(name)
        value, args = int(args[i + 1]), args[:i] + args[i + 2:]
        return value
    return default


batch = option("--batch", 32)
samples = option("--samples", 8)
env_name, spec, src, out, n_queries, per_query = args[0], args[1], Path(args[2]), Path(args[3]), int(args[4]), int(args[5])
torch_setup()
env = get_env(env_name)
robot = env.robot
teacher = make_planner(spec, env)
checker = ValidityChecker(env, "train")
cutoff = ValidityChecker(env, "train", margin=robot.dataset_cutoff)

dst = out / "datasets" / src.name
(dst / "contexts").mkdir(parents=True, exist_ok=True)
info = json.loads((src / "dataset.json").read_text())
info["distilled"] = {"teacher": spec, "checkpoint": teacher.checkpoint_info, "queries": n_queries,
                     "per_query": per_query, "samples": samples, "detours_only": detours_only}
(dst / "dataset.json").write_text(json.dumps(info, indent=1))
src_ctx = sorted((src / "contexts").glob("ctx_*.npz"))
for f in src_ctx:
    link = dst / "contexts" / f.name
    if not link.exists():
        link.symlink_to(f.resolve())
first_free = max(int(f.stem.split("_")[1]) for f in src_ctx) + 1


def fresh_query(i: int) -> tuple[np.ndarray, np.ndarray]:
    return fresh_pair(env, cutoff, checker, np.random.default_rng(stream_seed(f"fsdbench-distill:{env_name}:{i}", i)),
                      detours_only)


t0 = time.time()
written = kept_paths = tried = 0
todo = [i for i in range(n_queries) if not context_path(dst, first_free + i).exists()]
gen = torch.Generator().manual_seed(0)
for j in range(0, len(todo), batch):
    ids = todo[j:j + batch]
    pairs = [fresh_query(i) for i in ids]
    q_s = torch.as_tensor(np.repeat([p[0] for p in pairs], samples, 0), dtype=torch.float32)
    q_g = torch.as_tensor(np.repeat([p[1] for p in pairs], samples, 0), dtype=torch.float32)
    x = guided_samples(teacher, q_s, q_g, 64, gen)
    valid = np.asarray(checker.check(x).valid).reshape(len(ids), samples)
    x = x.reshape(len(ids), samples, 64, -1).numpy()
    for k, i in enumerate(ids):
        tried += 1
        good = x[k][valid[k]][:per_query]
        if not len(good):
            continue
        ctx = first_free + i
        save_arrays(context_path(dst, ctx), {"trajs": good.astype(np.float32), "vels": np.zeros_like(good, np.float32),
                                             "start": pairs[k][0], "goal": pairs[k][1]},
                    {"context": ctx, "generated": samples, "rrt_failures": 0, "gpmp_failures": int(samples - valid[k].sum()),
                     "kept": len(good), "timings": {}, "distilled_query": i})
        written += 1
        kept_paths += len(good)
    el = time.time() - t0
    print(f"{tried}/{len(todo)} queries, {written} contexts ({kept_paths} paths) written, "
          f"{valid.mean() * 100:.0f} % of this batch's samples valid; {el:.0f} s, {tried / el * 60:.0f} queries/min",
          flush=True)
