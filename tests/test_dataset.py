"""Expert datasets: validity of stored trajectories, resume, corruption, sharding, resampling."""

from dataclasses import replace

import numpy as np
import pytest

from fsdbench.config import DatasetConfig
from fsdbench.data import dataset as ds
from fsdbench.data.resample import path_to_trajectory, resample
from fsdbench.errors import CorruptArtifact, UserError
from fsdbench.geometry.validity import ValidityChecker
from fsdbench.registry import get_env


def _check_dataset(name, root):
    data = ds.load(root)
    env = get_env(name)
    assert len(data.trajs) > 0
    assert data.trajs.shape[1:] == (64, env.dof)
    res = ValidityChecker(env, "train").check(data.trajs.astype(np.float64))
    assert res.valid.all(), res.reason
    np.testing.assert_allclose(data.trajs[:, 0], data.start, atol=1e-6)
    np.testing.assert_allclose(data.trajs[:, -1], data.goal, atol=1e-6)
    return data


def test_smoke_simple2d(smoke_simple2d):
    _, root = smoke_simple2d
    data = _check_dataset("simple2d", root)
    st = data.stats()
    assert st["generated"] == 36 and st["kept"] == len(data.trajs)
    shape = data.shape_stats()
    assert shape["length_ratio"] >= 1.0 and shape["accel_energy"] > 0 and shape["excursion"] >= 0
    assert shape["context_spread"] >= 0 and 0.0 <= shape["straight_line_valid"] <= 1.0
    # a straight path: ratio 1, no acceleration, no excursion
    line = replace(data, trajs=np.linspace(data.start, data.goal, 64, axis=1).astype(np.float32))
    flat = line.shape_stats()
    assert flat["length_ratio"] == pytest.approx(1.0) and flat["accel_energy"] < 1e-6 and flat["excursion"] < 1e-6


def test_smoke_spheres3d(workdir):
    cfg = DatasetConfig.for_env("smoke", "panda", contexts=2, per_context=2)
    root = ds.build("spheres3d", cfg, workers=2, progress=False)
    _check_dataset("spheres3d", root)


def test_resume_and_corruption_give_identical_arrays(workdir, tmp_path, monkeypatch):
    cfg = DatasetConfig.for_env("smoke", "pointmass", contexts=4, per_context=3)
    root = ds.build("simple2d", cfg, workers=1, progress=False)
    ref = ds.load(root)
    # "interrupt": lose the last two contexts, truncate one that finished
    (root / "contexts" / "ctx_00003.npz").unlink()
    (root / "contexts" / "ctx_00002.npz").unlink()
    p1 = root / "contexts" / "ctx_00001.npz"
    p1.write_bytes(p1.read_bytes()[:100])
    with pytest.raises(CorruptArtifact):
        ds.load(root)
    ds.build("simple2d", cfg, workers=2, progress=False)
    again = ds.load(root)
    np.testing.assert_array_equal(ref.trajs, again.trajs)
    np.testing.assert_array_equal(ref.context, again.context)


def test_shards_union_equals_unsharded(tmp_path, monkeypatch):
    cfg = DatasetConfig.for_env("smoke", "pointmass", contexts=4, per_context=2)
    monkeypatch.setenv("FSDBENCH_HOME", str(tmp_path / "a"))
    full = ds.load(ds.build("simple2d", cfg, workers=2, progress=False))
    monkeypatch.setenv("FSDBENCH_HOME", str(tmp_path / "b"))
    ds.build("simple2d", cfg, shard="1/2", progress=False)
    root = ds.build("simple2d", cfg, shard="2/2", progress=False)
    merged = ds.load(root)
    np.testing.assert_array_equal(full.trajs, merged.trajs)
    np.testing.assert_array_equal(full.start, merged.start)


@pytest.mark.parametrize("spec", ["0/2", "3/2", "a/b", "1-2"])
def test_bad_shard(spec):
    with pytest.raises(UserError):
        ds.parse_shard(spec)


def _obstacle_clearance(env, trajs) -> np.ndarray:
    """Per path, the least signed distance of any waypoint to the training obstacles."""
    import torch

    sd = env.obstacles("train").sdf(torch.as_tensor(trajs, dtype=torch.float64))
    return sd.amin(dim=-1).numpy()


def test_clearance_keeps_paths_farther_from_obstacles_and_the_default_key(workdir):
    env = get_env("simple2d")
    default = DatasetConfig.for_env("smoke", "pointmass", contexts=3, per_context=4)
    wide = DatasetConfig.for_env("smoke", "pointmass", contexts=3, per_context=4, clearance=0.06)
    # the cpu datasets behind Table I (per_query.csv's dataset_id) keep their keys
    assert ds.config_key(DatasetConfig.for_env("cpu", "pointmass")) == "e9c1e06f"
    assert ds.config_key(DatasetConfig.for_env("cpu", "panda")) == "6f3acd86"
    assert ds.dataset_dir("simple2d", wide) != ds.dataset_dir("simple2d", default)
    near = _check_dataset("simple2d", ds.build("simple2d", default, progress=False))
    far = _check_dataset("simple2d", ds.build("simple2d", wide, progress=False))
    # the GPMP hinge is soft, so only the bulk of the paths is held to radius + c (0.01 + 0.06)
    robot_radius = float(env.robot.sphere_radii[0])
    assert np.median(_obstacle_clearance(env, far.trajs)) > robot_radius + 0.045
    assert np.median(_obstacle_clearance(env, far.trajs)) > np.median(_obstacle_clearance(env, near.trajs))
    # --gpmp-clearance moves only the hinge: the same contexts as the default, paths pushed farther out
    hinge = DatasetConfig.for_env("smoke", "pointmass", contexts=3, per_context=4, gpmp_clearance=0.06)
    assert ds.dataset_dir("simple2d", hinge) not in (ds.dataset_dir("simple2d", default),
                                                    ds.dataset_dir("simple2d", wide))
    pushed = _check_dataset("simple2d", ds.build("simple2d", hinge, progress=False))
    for c in range(3):
        np.testing.assert_array_equal(pushed.start[pushed.context == c][0], near.start[near.context == c][0])
        np.testing.assert_array_equal(pushed.goal[pushed.context == c][0], near.goal[near.context == c][0])
    assert np.median(_obstacle_clearance(env, pushed.trajs)) > np.median(_obstacle_clearance(env, near.trajs)) + 0.02


def _route_length(trajs: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(trajs, axis=1), axis=-1).sum(axis=1)


def test_simplified_paths_are_valid_no_longer_and_keep_the_contexts(smoke_simple2d, workdir):
    """--simplify (OMPL shortcutting before GPMP): the same start-goal pairs, every path valid, and
    the routes no longer than the unsimplified dataset's (smoke_simple2d: the same config otherwise)."""
    raw = ds.load(smoke_simple2d[1])
    cfg = DatasetConfig.for_env("smoke", "pointmass", contexts=6, per_context=6, rrt_simplify=True)
    assert ds.config_key(cfg) != ds.config_key(replace(cfg, rrt_simplify=False))
    short = _check_dataset("simple2d", ds.build("simple2d", cfg, progress=False))
    for c in range(6):
        np.testing.assert_array_equal(short.start[short.context == c][0], raw.start[raw.context == c][0])
    assert _route_length(short.trajs).mean() <= _route_length(raw.trajs).mean()


def test_a_stronger_gp_prior_gives_smoother_paths_on_the_same_contexts(smoke_simple2d, workdir):
    """--gpmp-sigma-gp: a smaller GP prior sigma (the reference's point mass: 0.01) gives paths of
    less acceleration energy for the same start-goal pairs and RRTConnect initialisations, all valid."""
    raw = ds.load(smoke_simple2d[1])
    cfg = DatasetConfig.for_env("smoke", "pointmass", contexts=2, per_context=6, gpmp_sigma_gp=0.003,
                                gpmp_relative_tol=0.0)
    assert len({ds.config_key(cfg), ds.config_key(replace(cfg, gpmp_sigma_gp=None)),
                ds.config_key(replace(cfg, gpmp_relative_tol=None))}) == 3
    smooth = _check_dataset("simple2d", ds.build("simple2d", cfg, progress=False))
    for c in range(2):
        np.testing.assert_array_equal(smooth.start[smooth.context == c][0], raw.start[raw.context == c][0])
    # the median of ∫‖q̈‖² over paths; measured: 0.79 of the default's
    energy = smooth.shape_stats()["accel_energy"]
    assert energy < 0.9 * raw.first_contexts(2).shape_stats()["accel_energy"]


def test_the_paper_profile_refines_with_the_references_500_gpmp_iterations():
    """mpd-reference §2.2: 500 GPMP2 iterations, no stopping rule; the options still override it."""
    for robot in ("pointmass", "panda"):
        paper = DatasetConfig.for_env("paper", robot)
        assert (paper.gpmp_max_iters, paper.gpmp_relative_tol) == (500, 0.0)
        assert DatasetConfig.for_env("paper", robot, gpmp_relative_tol=1e-3).gpmp_relative_tol == 1e-3
        assert DatasetConfig.for_env("cpu", robot).gpmp_relative_tol is None


@pytest.mark.parametrize("flag, value", [("gpmp_max_iters", 0), ("gpmp_sigma_gp", -0.1), ("gpmp_relative_tol", 1.5)])
def test_bad_gpmp_settings(flag, value):
    with pytest.raises(UserError, match="--gpmp-"):
        DatasetConfig.for_env("cpu", "pointmass", **{flag: value})


@pytest.mark.parametrize("c", [-0.01, 0.5])
def test_bad_clearance(c):
    with pytest.raises(UserError, match="clearance"):
        DatasetConfig.for_env("cpu", "pointmass", clearance=c)
    with pytest.raises(UserError, match="gpmp-clearance"):
        DatasetConfig.for_env("cpu", "pointmass", gpmp_clearance=c)


def test_bad_contexts():
    with pytest.raises(UserError):
        DatasetConfig.for_env("cpu", "pointmass", contexts=0)


def test_resample_endpoints_and_shared_tau():
    rng = np.random.default_rng(0)
    trajs = np.cumsum(rng.normal(size=(3, 64, 2)), axis=1)
    for n in (3, 50, 127, 1024):
        out = resample(trajs, n)
        np.testing.assert_array_equal(out[:, 0], trajs[:, 0])
        np.testing.assert_array_equal(out[:, -1], trajs[:, -1])
    fine = resample(trajs, 127)  # tau_j = j/126 contains every tau of the 64-point grid (j even)
    np.testing.assert_allclose(fine[:, ::2], trajs, atol=1e-10)


def test_path_to_trajectory_keeps_endpoints():
    pts = np.array([[0.0, 0.0], [0.5, 0.2], [0.5, 0.2], [1.0, 1.0]])
    t = path_to_trajectory(pts, 64)
    assert t.shape == (64, 2)
    np.testing.assert_array_equal(t[0], pts[0])
    np.testing.assert_array_equal(t[-1], pts[-1])
    st = get_env("simple2d")
    assert st.dof == 2


def test_segments_are_exact_sub_paths():
    from fsdbench.data.augment import segments

    rng = np.random.default_rng(0)
    trajs = np.cumsum(rng.normal(size=(4, 64, 2)), axis=1)
    full = segments(trajs, 2, 1.0, rng)  # full-length segments reproduce the trajectories
    np.testing.assert_allclose(full[::2], trajs, atol=1e-12)
    seg = segments(trajs, 3, 0.3, rng, n=50)
    assert seg.shape == (12, 50, 2)
    # every segment point lies on the trajectory's own cubic interpolant
    fine = resample(trajs, 20000)  # spacing ~0.005 along these random-walk paths
    for i, s in enumerate(seg):
        d = np.linalg.norm(fine[i // 3][:, None, :] - s[None], axis=-1).min(axis=0)
        assert d.max() < 0.01


def test_augmented_paths_reverse_then_segment():
    from fsdbench.data.augment import augmented_paths

    rng = np.random.default_rng(0)
    trajs = np.cumsum(rng.normal(size=(4, 64, 2)), axis=1)
    rev = augmented_paths(trajs, True, 0, 0.4, rng)
    np.testing.assert_array_equal(rev, trajs[:, ::-1])  # x(1 − τ): same points, ends swapped
    both = augmented_paths(trajs, True, 2, 1.0, np.random.default_rng(1))
    assert both.shape == (4 + 2 * 8, 64, 2)  # the reversed copies, then 2 segments of all 8 paths
    np.testing.assert_allclose(both[4::2], np.concatenate([trajs, trajs[:, ::-1]]), atol=1e-12)
    assert augmented_paths(trajs, False, 0, 0.4, rng).shape == (0, 64, 2)


def test_splices_join_two_crossing_paths_without_doubling_back():
    from fsdbench.data.augment import splices

    tau = np.linspace(0.0, 1.0, 64)[:, None]
    a = np.hstack([2 * tau - 1, 0 * tau])  # (-1, 0) -> (1, 0)
    b = np.hstack([0 * tau, 2 * tau - 1])  # (0, -1) -> (0, 1): crosses a at the origin
    # every waypoint is tried as a meeting point (12 tries per splice asked for > 124 waypoints)
    out = splices(np.stack([a, b]), 10, radius=0.05, min_cos=-1.0, rng=np.random.default_rng(0),
                  candidates_per_try=12)
    assert 2 <= len(out) <= 10 and out.shape[1:] == (64, 2)
    ends = {(tuple(o[0].round(6)), tuple(o[-1].round(6))) for o in out}
    assert ends == {((-1.0, 0.0), (0.0, 1.0)), ((0.0, -1.0), (1.0, 0.0))}  # a's start to b's end, and back
    for o in out:  # every waypoint lies on one of the two lines, off by at most the junction's gap
        assert (np.minimum(np.abs(o[:, 0]), np.abs(o[:, 1])) < 0.05).all()
    # at a right angle, a tangent threshold of cos 60° allows no splice
    assert len(splices(np.stack([a, b]), 10, 0.05, 0.5, np.random.default_rng(0), candidates_per_try=12)) == 0
    # paths farther apart than the radius never join
    assert len(splices(np.stack([a, a + [0.0, 0.1]]), 10, 0.05, -1.0, np.random.default_rng(0),
                       candidates_per_try=12)) == 0


def _descendants(pid: int) -> set[int]:
    """Live descendant pids of `pid` (Linux /proc)."""
    from pathlib import Path

    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = [int(k) for k in (task / "children").read_text().split()]
            except OSError:
                continue
            out.update(kids)
            todo.extend(kids)
    return out


def _alive(pid: int) -> bool:
    from pathlib import Path

    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not __import__("pathlib").Path("/proc/self/task").exists(), reason="needs Linux /proc")
@pytest.mark.parametrize("signame", ["SIGTERM", "SIGKILL"])
def test_killing_the_build_stops_the_workers_and_keeps_finished_contexts(workdir, signame):
    """Killing `fsdbench dataset` (SIGTERM, or SIGKILL, which it cannot catch) ends its worker
    processes too (none left orphaned) and what finished stays on disk for the re-run."""
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-m", "fsdbench.cli", "dataset", "--env", "simple2d",
                             "--profile", "smoke", "--contexts", "40", "--workers", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    contexts = lambda: list(workdir.glob("datasets/simple2d-*/contexts/*.npz"))  # noqa: E731
    deadline = time.time() + 60
    while not contexts() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert contexts(), "no context finished within 60 s"
    kids = _descendants(proc.pid)
    proc.send_signal(getattr(signal, signame))
    proc.wait(timeout=30)
    deadline = time.time() + 15  # a loaded machine may take a moment to end the workers
    while [k for k in kids if _alive(k)] and time.time() < deadline:
        time.sleep(0.2)
    assert not [k for k in kids if _alive(k)]
    assert contexts()


def test_first_contexts_keeps_the_lowest_context_ids(smoke_simple2d):
    _, root = smoke_simple2d
    data = ds.load(root)
    part = data.first_contexts(3)
    assert sorted(c["context"] for c in part.contexts) == [0, 1, 2]
    assert set(part.context.tolist()) == {0, 1, 2}
    assert len(part.trajs) == len(part.start) == len(part.goal) == len(part.context) == (data.context < 3).sum()
    np.testing.assert_array_equal(part.trajs, data.trajs[data.context < 3])
    assert "3ctx" in part.id
    for bad in (0, len(data.contexts) + 1):
        with pytest.raises(UserError, match="--contexts must be between 1 and"):
            data.first_contexts(bad)
