"""Shipped models (results/models/): lookup, integrity, storage precision, regeneration."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fsdbench import shipped
from fsdbench.errors import CorruptArtifact
from fsdbench.registry import get_env, get_planner_class

pytestmark = pytest.mark.xdist_group("shipped")  # one worker trains the module's smoke model

Q_S, Q_G = np.array([-0.8, -0.75]), np.array([0.8, 0.7])


@pytest.fixture(scope="module")
def smoke_model(smoke_simple2d, tmp_path_factory):
    """A 60-step smoke fsdmp model of simple2d, trained in the smoke dataset's home."""
    import os

    home, _ = smoke_simple2d
    old = os.environ.get("FSDBENCH_HOME")
    os.environ["FSDBENCH_HOME"] = str(home)
    try:
        path = get_planner_class("fsdmp").train("simple2d", profile="smoke", progress=False)
    finally:
        if old is None:
            os.environ.pop("FSDBENCH_HOME")
        else:
            os.environ["FSDBENCH_HOME"] = old
    return path


def _ship(checkpoint: Path, models: Path, precision: str) -> Path:
    from fsdbench.diffusion.checkpoint import load_checkpoint

    dest = models / "fsdmp" / "simple2d"
    shipped.release(load_checkpoint(checkpoint), dest, precision, {})
    return dest


def _plan(env, **options):
    from fsdbench.planner import Problem

    planner = get_planner_class("fsdmp")(env, **options)
    return planner, planner.plan(Problem(env, "train", Q_S, Q_G), 4, 64)


@pytest.mark.parametrize("precision", ["fp16", "bf16"])
def test_half_precision_weights_round_trip_into_the_same_architecture(smoke_model, tmp_path, precision):
    """Stored in fp16 / bf16, loaded back as fp32 into the architecture the manifest names: every
    weight within that format's rounding of the original, samples finite, endpoints exact."""
    import torch

    from fsdbench.diffusion.checkpoint import load_checkpoint

    dest = _ship(smoke_model, tmp_path, precision)
    manifest = json.loads((dest / shipped.MANIFEST).read_text())
    assert manifest["precision"] == precision and manifest["weights_bytes"] == (dest / shipped.WEIGHTS).stat().st_size
    original = load_checkpoint(smoke_model)["ema_state_dict"]
    back = shipped.load(dest)["ema_state_dict"]
    assert back.keys() == original.keys()
    rel = {"fp16": 2 ** -10, "bf16": 2 ** -7}[precision]
    for k, v in original.items():
        assert back[k].dtype == v.dtype
        if v.is_floating_point():
            torch.testing.assert_close(back[k], v, rtol=rel, atol=1e-4)
    env = get_env("simple2d")
    planner, out = _plan(env, checkpoint=dest)
    assert out.shape == (4, 64, 2) and np.isfinite(out).all()
    assert np.array_equal(out[:, 0], np.broadcast_to(Q_S, (4, 2))) and np.array_equal(out[:, -1], np.broadcast_to(Q_G, (4, 2)))
    assert "shipped model" in planner.model_origin and manifest["weights_sha256"][:12] in planner.model_origin


def test_work_directory_model_takes_precedence_and_a_corrupted_shipped_file_is_refused(
        smoke_model, tmp_path, monkeypatch):
    """With an empty work directory the shipped model plans (and says so); a model trained in the
    work directory wins and is reported as such; one changed byte of the shipped weights is
    refused with a one-line error naming the file."""
    models = tmp_path / "models"
    dest = _ship(smoke_model, models, "fp32")
    monkeypatch.setenv("FSDBENCH_MODELS", str(models))
    monkeypatch.setenv("FSDBENCH_HOME", str(tmp_path / "empty"))
    env = get_env("simple2d")
    planner, from_shipped = _plan(env)
    assert planner.checkpoint_path == dest and "shipped model" in planner.model_origin
    work = tmp_path / "work"
    (work / "models" / "fsdmp").mkdir(parents=True)
    shutil.copytree(smoke_model.parent, work / "models" / "fsdmp" / "simple2d")
    monkeypatch.setenv("FSDBENCH_HOME", str(work))
    planner, from_work = _plan(env)
    assert planner.checkpoint_path == work / "models" / "fsdmp" / "simple2d" / "last.pt"
    assert "work directory model" in planner.model_origin
    np.testing.assert_array_equal(from_work, from_shipped)  # fp32 weights: the same samples
    weights = dest / shipped.WEIGHTS
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0x01
    weights.write_bytes(bytes(data))
    monkeypatch.setenv("FSDBENCH_HOME", str(tmp_path / "empty"))
    with pytest.raises(CorruptArtifact, match="fails its sha256"):
        _plan(env)
    res = subprocess.run([sys.executable, "-m", "fsdbench.cli", "plan", "--method", "fsdmp", "--env", "simple2d",
                          "--query", "0", "--N", "1024", "--samples", "8"], capture_output=True, text=True)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().splitlines() == [res.stderr.strip()] and str(weights) in res.stderr


# one shipped model per robot, re-planned as released: 2 reference queries x 16 samples at N=64 and
# N=1024, seed 0. Tolerance: 2 of 16 samples per count. The same weights and noise give the same
# samples; only a sample within float round-off of an obstacle can flip between CPUs whose vector
# units order sums differently, and the released models put few samples near that boundary.
REGEN_TOLERANCE = 2


@pytest.mark.parametrize("method,env_name", [("fsdmp", "simple2d"), ("fsdmp", "warehouse")])
def test_shipped_models_regenerate_their_committed_valid_counts(method, env_name, monkeypatch, tmp_path):
    directory = shipped.root() / method / env_name
    if not (directory / shipped.MANIFEST).exists():
        pytest.skip(f"no shipped {method} model for {env_name}")
    monkeypatch.setenv("FSDBENCH_HOME", str(tmp_path))  # no work-directory model: the shipped one
    manifest = shipped.read_manifest(directory)
    planner = get_planner_class(method)(get_env(env_name), seed=manifest["regeneration"]["seed"])
    assert planner.checkpoint_path == directory
    counts = shipped.regeneration_counts(planner, get_env(env_name))
    expected = manifest["regeneration"]["valid_counts"]
    assert counts.keys() == expected.keys()
    for key, n in expected.items():
        assert abs(counts[key] - n) <= REGEN_TOLERANCE, (key, counts[key], n)


def test_shipped_files_stay_within_their_size_limits():
    files = [p for p in shipped.root().rglob("*") if p.is_file()]
    assert files, f"no shipped models under {shipped.root()}"
    assert all(p.stat().st_size <= shipped.MAX_FILE_BYTES for p in files)
    assert sum(p.stat().st_size for p in files) <= 150 * 2 ** 20
    for directory, manifest in shipped.shipped_models():
        assert shipped.sha256_file(directory / shipped.WEIGHTS) == manifest["weights_sha256"], directory


def test_shipped_models_trained_to_a_budget_match_their_environments_and_table_their_flops():
    """Every shipped model trained to a TFLOP budget trained its environment's cpu budget within 5 %
    (matched-budgets), and the tables find its FLOPs under both of its ids."""
    flops = shipped.shipped_flops()
    for directory, m in shipped.shipped_models():
        budget = m["train_config"].get("budget_tflop")
        assert flops[m["weights_sha256"][:16]] == flops[m["source_checkpoint"]] == m["budget"]["flops"]
        if budget is not None:
            expected = get_env(m["env"]).train_budget_tflop["cpu"] * 1e12
            assert budget == get_env(m["env"]).train_budget_tflop["cpu"], directory
            assert abs(m["budget"]["flops"] - expected) <= 0.05 * expected, directory


def test_release_counts_a_training_steps_flops_from_the_checkpoints_architecture(smoke_model):
    """The budget's FLOPs per step: one forward and backward pass of the checkpoint's architecture at
    its training batch and N, the same count `fsdbench bench` takes; a step of twice the batch
    counts about twice the FLOPs."""
    from fsdbench.diffusion.checkpoint import load_checkpoint
    from fsdbench.diffusion.training import step_flops
    from fsdbench.evaluation.bench import checkpoint_step_flops

    cls, env = get_planner_class("fsdmp"), get_env("simple2d")
    ck = load_checkpoint(smoke_model)
    per_step = checkpoint_step_flops(cls, env, ck)
    batch = ck["train_config"]["batch_size"]
    assert per_step == step_flops(*cls.bench_model(env, batch, 64, profile="smoke")) > 0
    assert 1.8 < step_flops(*cls.bench_model(env, 2 * batch, 64, profile="smoke")) / per_step < 2.2
    other = {**ck, "ema_state_dict": {k: v[:1] for k, v in ck["ema_state_dict"].items()}}
    assert checkpoint_step_flops(cls, env, other) is None  # another architecture: not counted


def test_release_ships_the_cheapest_precision_within_tolerance_and_models_lists_it(
        smoke_model, tmp_path, monkeypatch):
    """`fsdbench release`: from the work directory's checkpoint into the shipped tree, with the
    validation figure of every candidate precision, the chosen one within PRECISION_TOLERANCE of
    fp32, the regeneration counts and the budget; `fsdbench models` lists it; --N on a planner
    without per-N models is refused."""
    from typer.testing import CliRunner

    from fsdbench.cli import app
    from fsdbench.errors import UserError

    monkeypatch.setattr(shipped, "VAL_QUERIES", 3)
    monkeypatch.setattr(shipped, "VAL_SAMPLES", 4)
    monkeypatch.setenv("FSDBENCH_HOME", str(smoke_model.parents[3]))
    monkeypatch.setenv("FSDBENCH_MODELS", str(tmp_path / "models"))
    dest = shipped.release_model("fsdmp", "simple2d")
    manifest = shipped.read_manifest(dest)
    figures = manifest["validation_valid_rate"]["by_precision"]
    assert set(figures) == set(shipped.PRECISIONS) and manifest["precision"] in figures
    assert figures[manifest["precision"]] >= figures["fp32"] - shipped.PRECISION_TOLERANCE
    assert manifest["budget"]["steps"] == 60 and manifest["budget"]["flops"] == 60 * manifest["budget"]["flops_per_step"]
    counts = manifest["regeneration"]["valid_counts"]
    assert len(counts) == shipped.REGEN_QUERIES * len(shipped.REGEN_N)
    assert all(0 <= n <= shipped.REGEN_SAMPLES for n in counts.values())
    assert not list(dest.parent.glob(".*staging*"))  # the candidates' folders are gone
    out = CliRunner().invoke(app, ["models"])
    assert out.exit_code == 0 and "simple2d" in out.output and manifest["weights_sha256"][:12] in out.output
    with pytest.raises(UserError, match="without --N"):
        shipped.release_model("fsdmp", "simple2d", N=1024)
    # fp32 over the size limit: still measured as the reference, a half precision shipped
    monkeypatch.setattr(shipped, "PRECISION_TOLERANCE", 100.0)
    monkeypatch.setattr(shipped, "MAX_FILE_BYTES", manifest["parameters"] * 3)
    small = shipped.read_manifest(shipped.release_model("fsdmp", "simple2d"))
    assert small["precision"] == "bf16" and set(small["validation_valid_rate"]["by_precision"]) == set(shipped.PRECISIONS)


def test_reproduce_from_shipped_estimates_its_evaluation_from_the_released_rows():
    """`reproduce --from-shipped` prints, before it starts, the evaluation's expected minutes per
    environment from the planning and checking times of the released rows of the same cells."""
    from fsdbench.reproduce import estimate_text

    text = estimate_text("cpu", ["simple2d", "warehouse"], ["fsdmp", "gpmp", "no-such-planner"])
    lines = text.splitlines()
    assert lines[0].startswith("estimated evaluation time (50 queries x 100 samples per cell")
    assert lines[1].startswith("  simple2d: ") and " min" in lines[1]
    assert "cells without a timing" in lines[1]  # the unknown planner's cells
    assert lines[2].startswith("  warehouse: ")
