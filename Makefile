# Two commands on a fresh machine: `make demo` runs the main job on the embedded default
# (the RiskWorld study, no downloads), `make test` passes the tests. Both install first.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= runs/riskworld

.PHONY: install install-gpu demo test test-slow lint bench up down clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,lint]'
	touch $(STAMP)

install: $(STAMP)

# A GPU machine: the same pinned torch release, its CUDA build (pip's == pin admits the +cuXXX
# local version), then the project as `make install` installs it. CUDA_INDEX picks the build.
CUDA_INDEX ?= https://download.pytorch.org/whl/cu128
install-gpu:
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --index-url $(CUDA_INDEX) torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[test,lint]'
	$(BIN)/python -c "import torch; print('torch', torch.__version__, 'CUDA', torch.version.cuda, 'GPU', torch.cuda.is_available())"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m flows.riskworld --out $(OUT)

test: $(STAMP)
	$(BIN)/python -m pytest

test-slow: $(STAMP)
	$(BIN)/python -m pytest -m slow

# ruff (lint and format check) over all the code, mypy over the packages ([tool.mypy] in pyproject.toml).
LINT_PATHS := cabi_core tasks flows deployments tests benchmarks $(wildcard docs/*.py)
lint: $(STAMP)
	$(BIN)/ruff check $(LINT_PATHS)
	$(BIN)/ruff format --check $(LINT_PATHS)
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python benchmarks/ensemble_throughput.py
	$(BIN)/python benchmarks/learner_throughput.py --stack 4
	$(BIN)/python benchmarks/learner_throughput.py --stack 4 --learners bcq --obs-dim 39 --act-dim 28
	$(BIN)/python benchmarks/imagination_throughput.py
	$(BIN)/python benchmarks/cell_memory.py
	$(BIN)/python benchmarks/cell_memory.py --stacked 5 --task door-cloned --rows 1000000
	$(BIN)/python benchmarks/flop_floor.py --task hopper-medium
	$(BIN)/python benchmarks/scale_out.py

up: $(STAMP)
	$(BIN)/python -m deployments.stack up

down: $(STAMP)
	$(BIN)/python -m deployments.stack down

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache .mypy_cache
