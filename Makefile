# Quickstart targets. Both create .venv and install torch==2.13.0 FIRST (a local CPU build;
# anything else makes pip pull a multi-GB CUDA build), then the package with its dependencies.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --disable-pip-version-check torch==2.13.0
	$(BIN)/pip install -q --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	FSDBENCH_HOME=runs/demo $(BIN)/fsdbench demo

test: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check fsdbench envs planners tests

bench: $(STAMP)
	$(BIN)/fsdbench bench

clean:
	rm -rf runs/demo .pytest_cache
