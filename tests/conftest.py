import os

import pytest

os.environ.setdefault("FSDBENCH_THREADS", "1")


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """An isolated artifacts home for a test."""
    monkeypatch.setenv("FSDBENCH_HOME", str(tmp_path / "runs"))
    monkeypatch.setenv("FSDBENCH_MODELS", str(tmp_path / "shipped"))  # no shipped models unless a test ships one
    return tmp_path / "runs"


def pytest_collection_modifyitems(config, items):
    """Keep the collected tests where fixtures can see them (test_cli starts the commands its
    module's tests read)."""
    config.collected_items = list(items)


@pytest.fixture(scope="package")
def smoke_simple2d(tmp_path_factory):
    """A smoke dataset for simple2d, built once for the whole test run (shared by training tests)."""
    from fsdbench.config import DatasetConfig
    from fsdbench.data import dataset as ds

    home = tmp_path_factory.mktemp("smoke-home")
    old = os.environ.get("FSDBENCH_HOME")
    os.environ["FSDBENCH_HOME"] = str(home)
    try:
        cfg = DatasetConfig.for_env("smoke", "pointmass", contexts=6, per_context=6)
        root = ds.build("simple2d", cfg, workers=2, progress=False)
    finally:
        if old is None:
            os.environ.pop("FSDBENCH_HOME")
        else:
            os.environ["FSDBENCH_HOME"] = old
    return home, root
