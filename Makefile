# Quickstart targets. Both create .venv and install torch==2.13.0 FIRST (a local CPU build;
# anything else makes pip pull a multi-GB CUDA build), then the package with its dependencies.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint bench gpu-check gpu-wheels clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --disable-pip-version-check torch==2.13.0
	$(BIN)/pip install -q --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	FSDBENCH_HOME=runs/demo $(BIN)/fsdbench demo

# one xdist worker per core; a module that shares an expensive fixture stays on one worker (xdist_group)
test: $(STAMP)
	$(BIN)/python -m pytest -n auto --dist loadgroup

lint: $(STAMP)
	$(BIN)/ruff check fsdbench envs planners tests

bench: $(STAMP)
	$(BIN)/fsdbench bench

# The GPU check runs with the python that already holds the machine's own (CUDA) torch: this
# checkout's .venv where there is one, else python3. It never installs torch; fsdbench goes in with
# --no-deps, pytorch-kinematics and its two small pure-Python needs from .whl/ when that exists
# (`make gpu-wheels` fetches them where a package registry is reachable).
GPU_PY ?= $(shell test -x $(BIN)/python && echo $(BIN)/python || echo python3)
GPU_WHEELS := pytorch-kinematics==0.10.0 arm-pytorch-utilities==0.5.0 pytorch-seed==0.2.0

gpu-check:
	@$(GPU_PY) -c "import torch" 2>/dev/null || { echo "gpu-check: $(GPU_PY) has no torch"; exit 1; }
	@if [ -d .whl ]; then $(GPU_PY) -m pip install -q --no-index --no-deps --target .whl/site .whl/*.whl; fi
	@$(GPU_PY) -c "import importlib.metadata as m; m.version('fsdbench')" 2>/dev/null || \
		$(GPU_PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	PYTHONPATH=$${PYTHONPATH:+$$PYTHONPATH:}$(CURDIR)/.whl/site PYTHONUNBUFFERED=1 $(GPU_PY) -m fsdbench.gpu_check

gpu-wheels:
	$(PY) -m pip download -q --no-deps --only-binary=:all: -d .whl $(GPU_WHEELS)

clean:
	rm -rf runs/demo .pytest_cache
