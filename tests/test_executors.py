"""`--executor ray`: the same rows as the local executor, and a task whose worker dies is redone.

Runs on a local Ray instance of 2 CPUs (skipped where Ray is not installed: `pip install 'fsdbench[ray]'`)."""

import os
import signal
import sys

import pytest

from fsdbench.errors import UserError
from fsdbench.executors import LocalExecutor, make_executor

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.xdist_group("ray")  # one local Ray instance for the module

# the columns that say when, where and how fast a row was made: every other column must match
RUN_COLUMNS = ["plan_seconds", "check_seconds", "date", "host"]


@pytest.fixture(scope="module")
def ray_executor():
    ex = make_executor("ray")  # a local instance: 2 CPUs here, one task per CPU
    yield ex
    ray.shutdown()


def _eval(store, executor, queries: int = 6):
    from fsdbench.evaluation.runner import EvalSpec, run
    from fsdbench.evaluation.store import ResultStore

    spec = EvalSpec(["simple2d"], ["linear", "gpmp"], ["train", "extra"], [64], queries=queries, samples=2)
    out = run(spec, ResultStore(store), progress=False, executor=executor)
    return out, ResultStore(store).rows()


def test_eval_on_ray_writes_the_rows_the_local_executor_writes(ray_executor, workdir, tmp_path):
    local_out, local = _eval(tmp_path / "local", LocalExecutor())
    ray_out, remote = _eval(tmp_path / "ray", ray_executor)
    assert local_out["written"] == ray_out["written"] == 2 * 2 * 6
    key = ["setting", "method", "N", "query"]
    a = local.drop(columns=RUN_COLUMNS).sort_values(key).reset_index(drop=True)
    b = remote.drop(columns=RUN_COLUMNS).sort_values(key).reset_index(drop=True)
    assert a.equals(b)
    # a second run finds every row and starts no task
    again, _ = _eval(tmp_path / "ray", ray_executor)
    assert again["written"] == 0 and again["skipped"] == 24


def _die_on_first_try(args):
    """A unit whose first attempt kills its own worker process (a marker file remembers it)."""
    unit, marker_dir = args
    marker = os.path.join(marker_dir, f"tried-{unit}")
    if unit == 2 and not os.path.exists(marker):
        open(marker, "w").close()
        os.kill(os.getpid(), signal.SIGKILL)
    return unit * unit


def test_a_killed_workers_task_is_redone_and_nothing_is_lost(ray_executor, tmp_path):
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import tests/
    results = dict(ray_executor.map_unordered(_die_on_first_try, [(u, str(tmp_path)) for u in range(5)]))
    assert {u: r for (u, _), r in results.items()} == {u: u * u for u in range(5)}
    assert (tmp_path / "tried-2").exists()


def test_executor_names_are_checked():
    with pytest.raises(UserError, match="valid: local, ray"):
        make_executor("dask")
    with pytest.raises(UserError, match="--ray-address is for --executor ray"):
        make_executor("local", address="ray://head:10001")


def test_without_ray_the_executor_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(UserError, match=r"pip install 'fsdbench\[ray\]'") as err:
        make_executor("ray")
    assert "\n" not in str(err.value)


def test_dataset_contexts_built_on_ray_equal_the_local_pools(ray_executor, smoke_simple2d, tmp_path, monkeypatch):
    """Two contexts of the shared smoke dataset rebuilt as Ray tasks (a fresh worker process each,
    as OMPL's seeding needs): the same arrays as the local pool's files."""
    import numpy as np

    from fsdbench.config import DatasetConfig
    from fsdbench.data import dataset as ds

    _, local_root = smoke_simple2d
    monkeypatch.setenv("FSDBENCH_HOME", str(tmp_path / "runs"))
    cfg = DatasetConfig.for_env("smoke", "pointmass", contexts=6, per_context=6)
    root = ds.build("simple2d", cfg, shard="1/3", progress=False, executor=ray_executor)
    built = sorted((root / "contexts").glob("ctx_*.npz"))
    assert [p.name for p in built] == ["ctx_00000.npz", "ctx_00003.npz"]
    for p in built:
        (arrays, meta), (expect, expect_meta) = ds.load_arrays(p), ds.load_arrays(local_root / "contexts" / p.name)
        assert meta["sha256"] == expect_meta["sha256"]  # the digest of every array
        assert all(np.array_equal(arrays[k], expect[k]) for k in expect)
