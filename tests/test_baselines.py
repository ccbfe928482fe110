"""Baselines: MPD, MPD-Retrain, MPD-Spline (B-spline basis and fit) and the GPMP planner."""

import shutil
import sys

import numpy as np
import pytest
import torch
from scipy.interpolate import BSpline as ScipyBSpline

from fsdbench.errors import CorruptArtifact, UserError
from fsdbench.planner import Problem
from fsdbench.registry import get_env, get_planner_class

Q_S, Q_G = np.array([-0.8, -0.75]), np.array([0.8, 0.7])


@pytest.fixture
def smoke_home(smoke_simple2d, monkeypatch):
    home, _ = smoke_simple2d
    monkeypatch.setenv("FSDBENCH_HOME", str(home))
    return home


def _check(out, n, N, env):
    assert out.shape == (n, N, env.robot.dof)
    assert np.isfinite(out).all()
    assert np.array_equal(out[:, 0], np.broadcast_to(Q_S, (n, 2)))
    assert np.array_equal(out[:, -1], np.broadcast_to(Q_G, (n, 2)))


def test_registered():
    for name in ("mpd", "mpd-retrain", "mpd-spline", "gpmp"):
        cls = get_planner_class(name)
        assert cls.name == name
    assert not get_planner_class("gpmp").learned


# ---- MPD -------------------------------------------------------------------------------------------
def test_mpd_model_matches_reference():
    from planners.mpd import MPDDiffusion, unet_mults

    m = MPDDiffusion(2, 64)
    assert sum(p.numel() for p in m.parameters()) == 997_124  # mpd-reference §3.3, option 0
    # posterior std at t = 18..24 (mpd-reference §3.1, derived)
    ref = [0.266, 0.326, 0.400, 0.494, 0.614, 0.771, 0.971]
    assert np.allclose(m.post_std[18:].numpy(), ref, atol=1.5e-3)
    assert unet_mults(64) == (1, 2, 4) and unet_mults(1024) == (1, 2, 4, 4, 4, 4, 4)
    assert unet_mults(1000) is None


def test_mpd_guide_step_is_clipped_and_keeps_endpoints():
    from planners.mpd import MPDDiffusion, MPDGuide

    env = get_env("simple2d")
    m = MPDDiffusion(2, 64)
    m.set_normalizer(torch.tensor([-1.0, -1.0, -2.0, -2.0]), torch.tensor([1.0, 1.0, 2.0, 2.0]))
    g = MPDGuide(env, "extra", 64, w_collision=1e-2, w_smooth=1e-7, n_guide_steps=1)
    x = torch.rand(4, 64, 4, generator=torch.Generator().manual_seed(0)) * 1.6 - 0.8
    c0, c1 = x[:, 0].clone(), x[:, -1].clone()
    y = g(m, x, c0, c1)
    step = (y - x).norm(dim=-1)
    assert step.max() <= 1e-2 + 1e-7 + 1e-6  # clip before weighting: at most the weights per waypoint
    assert step.max() > 0  # some waypoint is in collision with the extra obstacles
    assert torch.equal(y[:, 0], c0) and torch.equal(y[:, -1], c1)


def test_mpd_untrained_names_command(workdir):
    env = get_env("simple2d")
    with pytest.raises(UserError, match="fsdbench train mpd --env simple2d"):
        get_planner_class("mpd")(env).load()
    with pytest.raises(UserError, match=r"fsdbench train mpd-retrain --env simple2d --N 128"):
        get_planner_class("mpd-retrain")(env).plan(Problem(env, "train", Q_S, Q_G), 2, 128)


def test_mpd_trains_plans_and_refuses_other_N(smoke_home, tmp_path):
    env = get_env("simple2d")
    cls = get_planner_class("mpd")
    ckpt = cls.train("simple2d", profile="smoke", steps=3, progress=False)
    planner = cls(env, seed=1)
    for setting, guide in (("train", False), ("extra", True)):
        _check(planner.plan(Problem(env, setting, Q_S, Q_G), 3, 64, guide=guide), 3, 64, env)
    with pytest.raises(UserError, match="mpd-retrain"):
        planner.plan(Problem(env, "train", Q_S, Q_G), 3, 1024)
    with pytest.raises(UserError, match="mpd-retrain"):
        cls.train("simple2d", profile="smoke", steps=3, N=1024, progress=False)
    # a truncated checkpoint is a corrupt artifact (checksum), so is an unreadable one without sidecar
    bad = tmp_path / "last.pt"
    shutil.copy(ckpt, bad)
    shutil.copy(ckpt.with_suffix(".pt.sha256"), tmp_path / "last.pt.sha256")
    bad.write_bytes(bad.read_bytes()[:1000])
    with pytest.raises(CorruptArtifact):
        cls(env, checkpoint=bad).load()
    (tmp_path / "last.pt.sha256").unlink()
    with pytest.raises(CorruptArtifact):
        cls(env, checkpoint=bad).load()


def test_cli_refuses_mpd_at_1024(smoke_home, monkeypatch, capsys):
    from fsdbench.cli import main

    monkeypatch.setattr(sys, "argv", ["fsdbench", "plan", "--method", "mpd", "--env", "simple2d", "--N", "1024",
                                      "--start=-0.8,-0.75", "--goal=0.8,0.7", "--samples", "2"])
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code == 2
    assert "mpd-retrain" in capsys.readouterr().err


def test_mpd_retrain_cli_train_and_plan(smoke_home, monkeypatch):
    """`fsdbench train mpd-retrain --N 128` through the CLI; the planner finds the N=128 model lazily."""
    from fsdbench.cli import main

    monkeypatch.setattr(sys, "argv", ["fsdbench", "train", "mpd-retrain", "--env", "simple2d", "--profile", "smoke",
                                      "--steps", "2", "--N", "128", "--device", "cpu"])
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code == 0
    env = get_env("simple2d")
    planner = get_planner_class("mpd-retrain")(env, seed=0)
    out = planner.plan(Problem(env, "extra", Q_S, Q_G), 2, 128, guide=True)
    _check(out, 2, 128, env)
    assert planner.load(128).horizon == 128
    with pytest.raises(UserError, match="--N 64"):  # no N=64 model was trained
        planner.plan(Problem(env, "train", Q_S, Q_G), 2, 64)
    with pytest.raises(UserError, match="nearest supported: 96, 104"):
        planner.check_N(100)
    # `fsdbench bench` times the resolutions that have a model and leaves the others out
    from fsdbench.evaluation.bench import planning_times

    times = planning_times("mpd-retrain", "simple2d", (64, 128), samples=2, repeats=1)
    assert set(times) == {(False, 128), (True, 128), "scaled_from", "untrained"} and not times["untrained"]
    with pytest.raises(UserError, match="fsdbench train mpd-retrain"):
        planning_times("mpd-retrain", "simple2d", (64,), samples=2, repeats=1)


@pytest.mark.parametrize("method", ["mpd-retrain", "fsdmp-white"])
def test_bench_times_an_untrained_planner_on_a_stand_in_model(smoke_home, tmp_path, method):
    """With no trained model, `fsdbench bench` times a freshly initialised one of the same
    architecture (one per N for mpd-retrain) and marks the row, instead of leaving it out."""
    from fsdbench.evaluation.bench import planning_times

    times = planning_times(method, "simple2d", (32, 64), samples=2, repeats=1, untrained_dir=tmp_path)
    assert times["untrained"] and {(False, 32), (True, 32), (False, 64), (True, 64)} <= set(times)
    assert all(v > 0 for k, v in times.items() if isinstance(k, tuple))
    stand_ins = {"mpd-retrain": ["mpd-retrain-simple2d-N32.pt", "mpd-retrain-simple2d-N64.pt"],
                 "fsdmp-white": ["fsdmp-white-simple2d-N64.pt"]}[method]
    assert sorted(p.name for p in tmp_path.glob("*.pt")) == stand_ins  # outside the models/ tree


# ---- MPD-Spline ------------------------------------------------------------------------------------
def test_bspline_basis_partition_of_unity_and_scipy():
    from planners.mpd_spline.bspline import BSpline

    rng = np.random.default_rng(0)
    for n, d in ((22, 5), (30, 5), (9, 3)):
        sp = BSpline(n, d)
        tau = np.concatenate([rng.random(300), [0.0, 1.0]])
        B, B1, B2 = sp.basis_derivatives(tau, 2)
        assert B.shape == (302, n)
        assert np.abs(B.sum(1) - 1).max() < 1e-12 and B.min() >= 0
        assert np.abs(B - ScipyBSpline.design_matrix(tau, sp.knots, d).toarray()).max() < 1e-12
        c = rng.standard_normal((n, 2))
        ref = ScipyBSpline(sp.knots, c, d)
        for k, Bk in enumerate((B, B1, B2)):
            assert np.abs(Bk @ c - ref(tau, k)).max() <= 1e-9 * max(1.0, np.abs(ref(tau, k)).max())


def test_bspline_counts_and_ddim_schedule():
    from planners.mpd_spline import ddim_timesteps
    from planners.mpd_spline.bspline import learnable_count

    assert [learnable_count(n) for n in (18, 22, 23, 30)] == [16, 16, 24, 24]
    pairs = ddim_timesteps(100, 15)
    assert len(pairs) == 15 and pairs[-1] == (1, 0)
    assert all(t > tn for t, tn in pairs[:-1])


def test_bspline_least_squares_fit_smooth_curves():
    from planners.mpd_spline.bspline import BSpline, fit_learnable

    tau = np.linspace(0, 1, 64)
    rng = np.random.default_rng(1)
    qs, qg = rng.uniform(-1, 1, (5, 2)), rng.uniform(-1, 1, (5, 2))
    h = 10 * tau**3 - 15 * tau**4 + 6 * tau**5  # zero velocity and acceleration at both ends
    bump = np.sin(np.pi * tau) ** 3
    amp = rng.uniform(-0.5, 0.5, (5, 1, 2))
    trajs = qs[:, None] + (qg - qs)[:, None] * h[None, :, None] + amp * bump[None, :, None]
    learn, fitted = fit_learnable(BSpline(22, 5), trajs, qs, qg)
    assert learn.shape == (5, 16, 2)
    assert np.sqrt(np.mean((fitted - trajs) ** 2)) < 1e-3
    assert np.allclose(fitted[:, 0], qs) and np.allclose(fitted[:, -1], qg)


def test_mpd_spline_trains_and_plans_any_N(smoke_home):
    env = get_env("simple2d")
    cls = get_planner_class("mpd-spline")
    cls.train("simple2d", profile="smoke", steps=3, progress=False)
    planner = cls(env, seed=0)
    assert planner.checkpoint_info["step"] == 3
    for N, setting, guide in ((64, "train", False), (1000, "extra", True), (5, "train", False)):
        _check(planner.plan(Problem(env, setting, Q_S, Q_G), 3, N, guide=guide), 3, N, env)


# ---- OMPL RRTConnect --------------------------------------------------------------------------------
def test_polyline_resampling_keeps_the_path():
    from fsdbench.data.resample import polyline_to_trajectory

    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.5], [0.2, 0.9]])
    out = polyline_to_trajectory(path, 17)
    assert out.shape == (17, 2) and np.array_equal(out[0], path[0]) and np.array_equal(out[-1], path[-1])
    for vertex in path:  # every corner is a waypoint: the polyline is unchanged
        assert np.isclose(np.abs(out - vertex).sum(axis=1), 0).any()
    steps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert np.isclose(steps.sum(), np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    assert polyline_to_trajectory(path, 3).shape == (3, 2)  # fewer points than vertices


@pytest.mark.parametrize("N", [64, 1024])
def test_ompl_rrtconnect_planner(N):
    """Every sample is the simplified RRTConnect path on the query's obstacles, at the dataset's
    clearance, so the exact checker accepts it at any N."""
    from fsdbench.geometry.validity import ValidityChecker

    env = get_env("simple2d")
    planner = get_planner_class("ompl-rrtconnect")(env, seed=0)
    assert not planner.learned and planner.table_block == "classical"
    out = planner.plan(Problem(env, "extra", Q_S, Q_G), 3, N)
    _check(out, 3, N, env)
    assert all(planner.found) and len(planner.sample_seconds) == 3
    assert ValidityChecker(env, "extra").check(out).valid.all()


def test_rrtconnect_says_when_the_wall_clock_cap_stopped_it():
    """A run stopped by the iteration count is host-independent; one stopped by the time cap is
    marked `capped` (the dataset counts those, docs/datasets.md)."""
    env = get_env("simple2d")
    rrt, cfg = get_planner_class("ompl-rrtconnect")(env, seed=0)._setup("extra")
    solved = rrt.solve(Q_S, Q_G, cfg.rrt_max_iterations, 60.0)
    assert solved.path is not None and not solved.capped
    assert not rrt.solve(Q_S, Q_G, 0, 60.0).capped  # the iteration count stopped it
    timed_out = rrt.solve(Q_S, Q_G, 10**9, 0.0)
    assert timed_out.capped and timed_out.path is None



def test_rrtconnect_set_up_is_freed_after_its_last_use():
    """OMPL holds the motion validator where Python's collector cannot see; the set-up must not be
    reachable from it, or every query of an `ompl-rrtconnect` cell keeps its planner alive."""
    import gc
    import weakref

    env = get_env("simple2d")
    rrt, cfg = get_planner_class("ompl-rrtconnect")(env, seed=0)._setup("extra")
    result = rrt.solve(Q_S, Q_G, cfg.rrt_max_iterations, 60.0)
    assert result.edge_checks > 0
    alive = weakref.ref(rrt)
    del rrt
    gc.collect()
    assert alive() is None

# ---- GPMP ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("N", [64, 128])
def test_gpmp_planner(N):
    env = get_env("simple2d")
    planner = get_planner_class("gpmp")(env, seed=0, max_iters=20)
    out = planner.plan(Problem(env, "extra", Q_S, Q_G), 2, N)
    _check(out, 2, N, env)


@pytest.mark.parametrize("method", ["fsdmp", "fsdmp-cl", "mpd", "mpd-spline", "mpd-spline-cl"])
def test_bench_training_step_runs_for_each_learned_planner(method):
    """`fsdbench bench` times one optimiser step of every learned planner's freshly built model."""
    from fsdbench.evaluation.bench import training_step

    r = training_step(method, "simple2d", batch=4, repeats=1, compile=False)  # compiled: test_fsdmp
    assert r["params"] > 0 and r["step_ms"] > 0 and r["gflops"] > 0
    if method.startswith("fsdmp"):  # fsdmp-cl's cpu recipe has 64 Fourier features; fsdmp the paper's 128
        paper = training_step(method, "simple2d", batch=4, repeats=1, compile=False, profile="paper")
        assert (r["params"], paper["params"]) == ((660_482 if method == "fsdmp-cl" else 668_674), 668_674)


def test_bench_names_the_cpu_and_its_widest_vector_unit():
    """perf.md names the CPU and its SIMD level: the same model name can hide different cores."""
    from fsdbench.evaluation.bench import gemm_peak_gflops, parse_cpuinfo

    text = ("processor\t: 0\nmodel name\t: AMD EPYC 9R14\nflags\t\t: fpu sse2 avx avx2 fma\n\n"
            "processor\t: 1\nmodel name\t: other\nflags\t\t: fpu sse2 avx avx2 avx512f\n")
    assert parse_cpuinfo(text) == {"model": "AMD EPYC 9R14", "simd": "AVX2"}
    assert parse_cpuinfo(text.replace("fma\n", "fma avx512f avx512bw\n", 1))["simd"] == "AVX-512"
    assert parse_cpuinfo("")["simd"] == "unknown"
    assert gemm_peak_gflops(n=64, repeats=1) > 0
