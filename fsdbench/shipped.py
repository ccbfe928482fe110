"""Shipped models: the trained models behind the released tables, committed under results/models/.

One directory per model, `results/models/<method>/<env>[-<tag>]/` (the tag of a per-N model is
`N<N>`), holding the EMA weights in `weights.safetensors` (stored in fp32, fp16 or bf16, computed
in fp32) and `model.json`: what rebuilds the model (class, init arguments, normalisation inside
them), where it came from (dataset id, commit, versions, host CPU), its training budget, the
sha256 of the weights, the validation figures that chose its storage precision, and the
regeneration figures a test re-plans. A learned planner uses the work directory's model when
there is one, else the shipped one (`fsdbench.learned.resolve_model_path`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

from fsdbench.errors import CorruptArtifact, UserError

WEIGHTS = "weights.safetensors"
MANIFEST = "model.json"
PRECISIONS = ("fp32", "fp16", "bf16")
MAX_FILE_BYTES = 10 * 1024 * 1024  # the largest file a shipped model may hold
#: the valid rate a cheaper storage precision may lose on the validation queries (points)
PRECISION_TOLERANCE = 1.0
#: the regeneration check a test re-plans: reference queries × samples at these N, seed 0
REGEN_QUERIES, REGEN_SAMPLES, REGEN_N = 2, 16, (64, 1024)
#: the validation queries × samples on which `release` compares storage precisions (prior, N=64)
VAL_QUERIES, VAL_SAMPLES = 50, 20


def root() -> Path:
    """The shipped models' home: $FSDBENCH_MODELS, else results/models of this checkout."""
    env = os.environ.get("FSDBENCH_MODELS")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "results" / "models"


def released_rows() -> Path:
    """The released per-query rows of this checkout (results/per_query.csv)."""
    return Path(__file__).resolve().parents[1] / "results" / "per_query.csv"


def model_path(method: str, env_name: str, tag: str = "") -> Path:
    return root() / method / (env_name + (f"-{tag}" if tag else ""))


def sha256_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def read_manifest(directory: Path) -> dict:
    path = Path(directory) / MANIFEST
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"no shipped model at {directory} (no {MANIFEST})") from None
    except json.JSONDecodeError:
        raise CorruptArtifact(f"shipped model manifest {path} is not valid JSON") from None


def load(directory: Path) -> dict:
    """A checkpoint-like record of the shipped model in `directory` (fp32 EMA weights as
    `ema_state_dict`, with the manifest's fields); a weights file whose sha256 differs from the
    manifest's is refused."""
    import torch
    from safetensors.torch import load_file

    directory = Path(directory)
    if not (directory / MANIFEST).exists():
        raise UserError(f"no shipped model at {directory}; train one (`fsdbench train`) and ship it "
                        f"(`fsdbench release`), or use the work directory's")
    manifest = read_manifest(directory)
    weights = directory / WEIGHTS
    if not weights.is_file():
        raise CorruptArtifact(f"shipped model {directory} has no {WEIGHTS}")
    digest = sha256_file(weights)
    if digest != manifest.get("weights_sha256"):
        raise CorruptArtifact(f"shipped model {weights} fails its sha256 (modified or truncated); "
                              f"restore it with `git checkout -- {weights}`")
    try:
        state = {k: v.to(torch.float32) if v.is_floating_point() else v for k, v in load_file(weights).items()}
    except Exception as exc:
        raise CorruptArtifact(f"shipped model {weights} is unreadable ({type(exc).__name__})") from None
    return {**manifest, "ema_state_dict": state, "sha256": digest, "origin": "shipped", "path": str(directory)}


def release(checkpoint: dict, directory: Path, precision: str, extra: dict, size_limit: bool = True) -> dict:
    """Write `checkpoint`'s EMA weights at `precision` and its manifest into `directory`
    (atomically per file); returns the manifest. `size_limit`: refuse weights over MAX_FILE_BYTES
    (what is shipped; a staging copy that is only measured need not fit)."""
    import torch
    from safetensors.torch import save_file

    from fsdbench.data.storage import write_json

    dtype = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}[precision]
    state = {k: (v.to(dtype) if v.is_floating_point() else v).contiguous()
             for k, v in checkpoint["ema_state_dict"].items()}
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / f".{WEIGHTS}.{os.getpid()}.tmp"
    save_file(state, str(tmp))
    size = tmp.stat().st_size
    if size_limit and size > MAX_FILE_BYTES:
        tmp.unlink()
        raise UserError(f"the {precision} weights take {size / 2**20:.1f} MiB, over the "
                        f"{MAX_FILE_BYTES / 2**20:.0f} MiB a shipped file may hold")
    os.replace(tmp, directory / WEIGHTS)
    keep = ("method", "env", "train_N", "model_class", "init_args", "train_config", "step", "train_seconds",
            "val_loss", "dataset_id", "profile", "commit", "versions", "training_precision", "segments",
            "reverse", "splices")
    manifest = {**{k: checkpoint[k] for k in keep if k in checkpoint},
                "source_checkpoint": checkpoint.get("sha256", "")[:16], "precision": precision,
                "weights_sha256": sha256_file(directory / WEIGHTS), "weights_bytes": size,
                **extra}
    write_json(directory / MANIFEST, manifest)
    return manifest


def update_manifest(directory: Path, **fields) -> dict:
    """Add `fields` to a shipped model's manifest (its weights are untouched)."""
    from fsdbench.data.storage import write_json

    manifest = {**read_manifest(directory), **fields}
    write_json(Path(directory) / MANIFEST, manifest)
    return manifest


def shipped_models() -> list[tuple[Path, dict]]:
    """Every shipped model: (directory, manifest), sorted by method and environment."""
    return [(p.parent, read_manifest(p.parent)) for p in sorted(root().glob(f"*/*/{MANIFEST}"))]


def shipped_ids() -> dict[str, dict]:
    """checkpoint id -> manifest of every shipped model, under both ids its rows may carry (its
    weights' and its work-directory original's, as `backed_cells`)."""
    out = {}
    for _, m in shipped_models():
        for ck in (m.get("weights_sha256", "")[:16], m.get("source_checkpoint")):
            if ck:
                out[ck] = m
    return out


def shipped_flops() -> dict[str, float]:
    """checkpoint id -> training FLOPs of every shipped model that records them (`shipped_ids`)."""
    return {ck: float(m["budget"]["flops"]) for ck, m in shipped_ids().items() if (m.get("budget") or {}).get("flops")}


def host_cpu() -> str:
    """The CPU's model, vector unit and core count (the budget's minutes depend on them)."""
    from fsdbench.evaluation.bench import cpu_description

    cpu = cpu_description()
    return f"{cpu['model']} ({cpu['simd']}), {os.cpu_count()} cores"


def valid_counts(planner, env, n_queries: int, samples: int, Ns=REGEN_N) -> tuple[dict, dict]:
    """Valid samples of each of the first `n_queries` reference queries of the train setting at each
    N (prior, the planner's seed), keyed `q<query>_N<N>`, and the mean planning seconds per N."""
    import time

    from fsdbench.evaluation import queries
    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.planner import Problem

    index, starts, goals = queries.select(env, "train", n_queries)
    checker = ValidityChecker(env, "train")
    counts, seconds = {}, {}
    for N in (n for n in Ns if planner.supports(n)):
        t = 0.0
        for q, s, g in zip(index, starts, goals, strict=True):
            t0 = time.perf_counter()
            trajs = planner.plan(Problem(env, "train", s, g), samples, N)
            t += time.perf_counter() - t0
            counts[f"q{int(q)}_N{N}"] = int(checker.check(trajs).valid.sum())
        seconds[N] = t / len(index)
    return counts, seconds


def regeneration_counts(planner, env, Ns=REGEN_N) -> dict:
    """The figures the regeneration test re-plans: `valid_counts` of REGEN_QUERIES × REGEN_SAMPLES."""
    return valid_counts(planner, env, REGEN_QUERIES, REGEN_SAMPLES, Ns)[0]


def validation_valid_rate(planner, env, queries_: int, samples: int, N: int = 64) -> float:
    """Prior valid rate (%) on the first validation queries (never the evaluation queries), seed 0."""
    from fsdbench.evaluation import queries
    from fsdbench.evaluation.curves import quick_valid_rate

    starts, goals = queries.load(env, "val", queries_)
    return 100 * quick_valid_rate(planner, env, planner.load(), starts, goals, N, samples)


def release_model(method: str, env_name: str, N: int | None = None, precision: str = "auto",
                  console=None) -> Path:
    """Copy the work directory's trained model of (method, env[, N]) into results/models/ with its
    manifest: at the cheapest storage precision whose validation valid rate stays within
    PRECISION_TOLERANCE points of fp32 (`precision="auto"`), after checking that it loads and plans."""
    import time

    from fsdbench.diffusion.checkpoint import load_checkpoint
    from fsdbench.learned import model_dir
    from fsdbench.registry import get_env, get_planner_class

    cls = get_planner_class(method)
    if not getattr(cls, "learned", False):
        raise UserError(f"planner '{method}' has no trained model to release")
    if precision != "auto" and precision not in PRECISIONS:
        raise UserError(f"unknown precision '{precision}'; valid: auto, {', '.join(PRECISIONS)}")
    if N is not None and not cls.model_per_N:
        raise UserError(f"planner '{method}' keeps one model for every N; release it without --N")
    env = get_env(env_name)
    options = {"N": N} if cls.model_per_N and N else {}
    tag = cls.tag_for(options) if cls.model_per_N else ""
    source = model_dir(method, env_name, tag) / "last.pt"
    if not source.exists():
        raise UserError(f"no trained {method} model for {env_name} in the work directory ({source}); "
                        f"run `{cls.train_command(env_name, **options)}` first")
    ck = load_checkpoint(source)
    dest = model_path(method, env_name, tag)
    candidates = PRECISIONS if precision == "auto" else (precision,)
    val_N = int(options.get("N", getattr(cls, "default_N", 64))) if cls.model_per_N else 64
    t0 = time.perf_counter()
    figures, chosen = {}, None
    staging = dest.parent / f".{dest.name}.staging"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        for p in candidates:
            release(ck, staging / p, p, {}, size_limit=False)  # measured only: fp32 is the reference
            planner = cls(env, checkpoint=staging / p, **options)
            figures[p] = round(validation_valid_rate(planner, env, VAL_QUERIES, VAL_SAMPLES, val_N), 2)
            if console:
                console.print(f"{method} {env_name} stored in {p}: {figures[p]:.2f} % valid on the validation queries")
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    for p in reversed(candidates):  # the cheapest first: bf16, fp16, then fp32
        if figures[p] >= figures.get("fp32", figures[p]) - PRECISION_TOLERANCE:
            chosen = p
            break
    from fsdbench.evaluation.bench import checkpoint_step_flops

    # the training loop records its FLOPs per step; older checkpoints get them recounted
    per_step = ck.get("flops_per_step") or checkpoint_step_flops(cls, env, ck)
    budget = {"steps": ck.get("step"), "train_minutes": round(ck.get("train_seconds", 0.0) / 60, 2),
              "host_cpu": ck.get("host_cpu") or host_cpu(), "train_device": ck.get("train_device", "cpu"),
              "flops_per_step": per_step,
              "flops": per_step * int(ck.get("step", 0)) if per_step else None}
    release(ck, dest, chosen, {"budget": budget, "validation_valid_rate": {
        "queries": VAL_QUERIES, "samples": VAL_SAMPLES, "N": val_N, "by_precision": figures,
        "tolerance_points": PRECISION_TOLERANCE}})
    planner = cls(env, checkpoint=dest, **options)
    manifest = update_manifest(dest, parameters=sum(p.numel() for p in planner.load().parameters()), regeneration={"seed": 0, "samples": REGEN_SAMPLES,
                                                   "valid_counts": regeneration_counts(
                                                       planner, env, (val_N,) if cls.model_per_N else REGEN_N)})
    if console:
        console.print(f"released {dest} ({manifest['precision']}, {manifest['weights_bytes'] / 1e6:.2f} MB, "
                      f"sha256 {manifest['weights_sha256'][:12]}) in {time.perf_counter() - t0:.0f} s")
    return dest


def backed_cells(per_query: Path | None = None) -> dict[str, str]:
    """checkpoint id -> the released table cells whose rows it produced ("setting N=..., ..."),
    from results/per_query.csv. A shipped model's rows carry its weights' id (their first 16 hex
    digits); rows of its work-directory original carry `source_checkpoint`."""
    import pandas as pd

    path = per_query or released_rows()
    if not path.is_file():
        return {}
    rows = pd.read_csv(path, usecols=["env", "setting", "method", "N", "checkpoint_id"]).dropna()
    return {ck: ", ".join(f"{s} N={n}" for s, n in sorted({(r.setting, int(r.N)) for r in g.itertuples()}))
            for ck, g in rows.groupby("checkpoint_id")}
