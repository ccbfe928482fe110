"""`--device`: names resolved or refused in one line, and every tensor of the learned stages on the
chosen device.

Placement is checked on PyTorch's `meta` device standing in for an accelerator: an op that mixes
a CPU tensor into device tensors fails there exactly as it would on CUDA, so a training step, a
sampler or a guidance cost that builds a tensor on the wrong device fails these tests on a CPU-only
machine. (`meta` has no values, so what depends on them (the checker's verdicts, the -cl variants'
collision term, pytorch-kinematics' forward kinematics of the Panda) is covered by the GPU check
instead: `make gpu-check`.)"""

import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch

from fsdbench import device
from fsdbench.errors import UserError
from fsdbench.planner import Problem
from fsdbench.registry import get_env, get_planner_class

LEARNED = ("fsdmp", "mpd", "mpd-spline")
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")


def test_cpu_and_auto_resolve_here():
    assert device.resolve("cpu") == torch.device("cpu")
    assert device.resolve("auto").type in ("cuda", "mps", "cpu")
    assert device.available()[-1] == "cpu"


@no_cuda
@pytest.mark.parametrize("spec", ["cuda", "cuda:0", "CUDA:1"])
def test_cuda_without_cuda_is_one_line_naming_the_valid_devices(spec):
    with pytest.raises(UserError) as err:
        device.resolve(spec)
    msg = str(err.value)
    assert "\n" not in msg and "no CUDA device" in msg and "valid here: auto" in msg and "cpu" in msg


@pytest.mark.parametrize("spec", ["tpu", "cuda:x", "gpu0"])
def test_unknown_device_names_the_choices(spec):
    with pytest.raises(UserError, match="cuda"):
        device.resolve(spec)


def test_random_draws_are_the_same_on_every_device():
    g = lambda: torch.Generator().manual_seed(7)  # noqa: E731
    a = device.randn((4, 3), g(), device=torch.device("cpu"))
    b = device.randn((4, 3), g(), device=torch.device("meta"))
    assert b.device.type == "meta" and b.shape == a.shape
    assert torch.equal(a, torch.randn((4, 3), generator=g()))
    assert torch.equal(device.randint(0, 10, (5,), g()), torch.randint(0, 10, (5,), generator=g()))


@contextmanager
def default_device(name: str):
    """The process default device set to `name` for a block, restored after."""
    torch.set_default_device(name)
    try:
        yield torch.device(name)
    finally:
        torch.set_default_device(None)


@pytest.fixture
def on_meta():
    with default_device("meta") as dev:
        yield dev


def _problem(env) -> Problem:
    lo, hi = np.asarray(env.robot.q_lower), np.asarray(env.robot.q_upper)
    return Problem(env, "train", lo + 0.3 * (hi - lo), lo + 0.7 * (hi - lo))


@pytest.mark.parametrize("name", LEARNED)
def test_a_training_step_runs_with_every_tensor_on_the_device(name, on_meta):
    from fsdbench.diffusion.training import TrainConfig, step_loss

    cls, env = get_planner_class(name), get_env("simple2d")
    with torch.device("cpu"):
        model, batch = cls.bench_model(env, 4, 64)
    model.to(on_meta)
    batch = {k: v.to(on_meta) for k, v in batch.items()}
    loss = step_loss(model, batch, torch.Generator().manual_seed(0), TrainConfig())
    loss.backward()
    assert loss.device.type == "meta"
    assert all(p.grad is None or p.grad.device.type == "meta" for p in model.parameters())


# each sampler once, the guided path of the two whose guidance differs most (the suite's time)
@pytest.mark.parametrize(("name", "guide"), [("fsdmp", False), ("fsdmp", True), ("mpd", False), ("mpd-spline", True)])
def test_the_sampler_runs_on_the_device(name, guide, on_meta):
    cls, env = get_planner_class(name), get_env("simple2d")
    with torch.device("cpu"):
        model, _ = cls.bench_model(env, 4, 64)
    planner = cls(env, checkpoint=Path("unused.pt"))
    planner._model, planner._ckpt = model.to(on_meta).eval(), {"sha256": "0" * 64}
    out = planner.sample(_problem(env), 3, 64, guide=guide)
    assert out.device.type == "meta" and tuple(out.shape) == (3, 64, env.robot.dof)


def _cli(monkeypatch, *args) -> None:
    from fsdbench.cli import main

    monkeypatch.setattr(sys, "argv", ["fsdbench", *args])
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code == 0


# mpd trains through the CLI with --device cpu in test_baselines (mpd-retrain)
@pytest.mark.parametrize("name", ["fsdmp", "mpd-spline"])
def test_trains_saves_reloads_and_plans_with_device_cpu_then_plans_on_another_device(
        name, smoke_simple2d, workdir, monkeypatch, capsys):
    home, _ = smoke_simple2d
    workdir.mkdir(parents=True)
    (workdir / "datasets").symlink_to(home / "datasets")
    _cli(monkeypatch, "train", name, "--env", "simple2d", "--profile", "smoke", "--steps", "2", "--device", "cpu")
    _cli(monkeypatch, "plan", "--method", name, "--env", "simple2d", "--start=-0.8,-0.75", "--goal=0.8,0.7",
         "--samples", "2", "--device", "cpu")
    out = capsys.readouterr().out
    assert "device: cpu" in out and "/2 valid" in out
    # the CPU-trained checkpoint, loaded with another device current: the model moves there
    with default_device("meta"):
        planner = get_planner_class(name)(get_env("simple2d"))
        assert {p.device.type for p in planner.load().parameters()} == {"meta"}
        assert planner.sample(_problem(planner.env), 2, 64).device.type == "meta"


# ---- on a CUDA machine only (`make gpu-check` runs these; skipped elsewhere) -------------------
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


def _fresh_env(name: str):
    """A new environment object (its robot's tables are built on the device current at first use)."""
    from importlib import import_module

    return import_module(f"envs.{name}").make_env()


@pytest.fixture
def on_cuda():
    with default_device("cuda:0") as dev:
        yield dev


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("name", (*LEARNED, "fsdmp-cl", "mpd-cl", "mpd-spline-cl"))
@pytest.mark.parametrize("env_name", ["simple2d", "spheres3d"])
def test_gpu_training_step_of_every_learned_planner(name, env_name, on_cuda):
    from fsdbench.diffusion.training import TrainConfig, step_loss
    from fsdbench.learned import collision_cost

    cls, env = get_planner_class(name), _fresh_env(env_name)
    model, batch = cls.bench_model(env, 8, 64)
    cfg = TrainConfig(**cls.train_settings(env_name))
    loss = step_loss(model, batch, torch.Generator().manual_seed(0), cfg, collision_cost(env, cfg))
    loss.backward()
    assert loss.device.type == "cuda" and torch.isfinite(loss)


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("name", LEARNED)
def test_gpu_guided_sampling_of_the_panda(name, on_cuda):
    cls, env = get_planner_class(name), _fresh_env("spheres3d")
    model, _ = cls.bench_model(env, 4, 64)
    planner = cls(env, checkpoint=Path("unused.pt"))
    planner._model, planner._ckpt = model.eval(), {"sha256": "0" * 64}
    out = planner.plan(_problem(env), 4, 64, guide=True)
    assert out.shape == (4, 64, 7) and np.isfinite(out).all()


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("env_name", ["dense2d", "spheres3d", "warehouse"])
def test_gpu_checker_verdicts_equal_the_cpu_checkers(env_name):
    from fsdbench.geometry.validity import ValidityChecker

    cpu_env = _fresh_env(env_name)
    lo, hi = np.asarray(cpu_env.robot.q_lower), np.asarray(cpu_env.robot.q_upper)
    rng = np.random.default_rng(0)
    a, b = rng.uniform(lo, hi, (400, lo.size)), rng.uniform(lo, hi, (400, lo.size))
    tau = np.linspace(0, 1, 64)[None, :, None]
    trajs = (1 - tau) * a[:, None] + tau * b[:, None]
    want = ValidityChecker(cpu_env, "extra").check(trajs, exhaustive=True)
    with default_device("cuda:0"):
        got = ValidityChecker(_fresh_env(env_name), "extra").check(trajs, exhaustive=True)
    assert 0 < want.valid.sum() < len(trajs) or env_name != "spheres3d"
    assert np.array_equal(got.valid, want.valid) and list(got.reason) == list(want.reason)
    assert np.array_equal(got.n_colliding, want.n_colliding)
