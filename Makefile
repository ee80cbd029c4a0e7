# Two entry points for a fresh machine: `make demo` and `make test`.
# torch==2.13.0 is pinned in the project's pip call: pip takes the CPU wheel on disk, never a CUDA build.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH ?= torch==2.13.0

.PHONY: demo test test-gpu lint bench docs clean

# The venv's own pip (23.2, from ensurepip) resolves the dev extra against this machine's three
# indexes in about 45 s; a current pip takes about 20 s (measured). So the venv is made without
# ensurepip's pip and setuptools (5 s) and this Python's pip puts a current pip, setuptools and
# wheel in it (ensurepip and an upgrade where this Python has no pip that can); the project is
# then built with them (--no-build-isolation: no temporary build environment to install).
# -qq: pip's errors only (a current pip also prints the build backend's notes at -q).
BUILD_TOOLS = "pip>=25,<27" "setuptools>=77" wheel
$(BIN)/python:
	$(PYTHON) -m venv --without-pip $(VENV)
	$(PYTHON) -m pip --python $(BIN)/python install -qq $(BUILD_TOOLS) 2>/dev/null || \
	  { $(BIN)/python -m ensurepip >/dev/null && $(BIN)/python -m pip install -qq --upgrade $(BUILD_TOOLS); }

# One pip call: torch pinned beside the project, so that the CPU wheel is chosen and everything
# is resolved and installed once.
$(VENV)/.core: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -qq --no-build-isolation "$(TORCH)" -e .
	touch $@

# --no-compile: pip byte-compiles every installed file, one at a time (about 45 CPU s for the dev
# extra's 15 000 files, 2.2 GB); the suite imports about a sixth of them, and `make test` lets
# Python compile those at their first import and keep the result (PYTHONDONTWRITEBYTECODE= below).
$(VENV)/.dev: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -qq --no-build-isolation --no-compile "$(TORCH)" -e ".[dev]"
	touch $@ $(VENV)/.core

# Bytecode of what the suite imports (about 3 300 of the 15 000 installed files, about 11 CPU s),
# compiled once after the install by importing it in two processes at once, so that pytest's two
# workers do not each compile torch at their start (a fresh clone's first run, measured: pytest
# about 10 s faster, the install about 9 s slower). Anything else compiles at its first import.
# After WARM_1, one `pytest --collect-only` writes the test files' assertion-rewritten bytecode
# (tests/__pycache__/*-pytest-*.pyc, about 5 CPU s): each worker collects every file, and on a
# fresh clone each would rewrite them all at once (measured: a collection 11.1 CPU s without that
# cache, 6.0 with it). Its status is the test run's to report.
WARM_1 = import torch, torch.testing, torch.distributed.tensor, pyro, sympy, torchpref, torchpref.learner, torchpref.pool
WARM_2 = import ray, scipy.stats, matplotlib.pyplot, tensorboard, playwright.sync_api, gymnasium, pytest, xdist
COLLECT = -m pytest -q --collect-only -p no:xdist -p no:cacheprovider
$(VENV)/.bytecode: $(VENV)/.dev
	@export PYTHONDONTWRITEBYTECODE= OMP_NUM_THREADS=1; \
	  { $(BIN)/python -c "$(WARM_1)" && { $(BIN)/python $(COLLECT) >/dev/null 2>&1 || true; }; } & first=$$!; \
	  $(BIN)/python -c "$(WARM_2)"; second=$$?; \
	  wait $$first && exit $$second
	touch $@

demo: $(VENV)/.core
	$(BIN)/torchpref run

# The suite on every core (pytest-xdist): each test file on one worker, the longest files first
# (tests/conftest.py). `make test WORKERS=0` runs it in this process alone.
# One worker more than the CPUs: while a worker waits (a Ray head or a server starting, a
# browser, a timeout a test checks) the others keep every core busy. Measured on 2 cores: with
# pytest-xdist's own order of files, 244 s with 3 workers against 271 s with 2 (a fresh clone);
# with the longest files first, as now, equal within the machine's drift (in place, alternated:
# 198.6 and 216.2 s with 3, 204.4 and 196.3 s with 2, the 2 leaving about 20 CPU s idle).
WORKERS ?= $(shell $(PYTHON) -c "import os; print(len(getattr(os, 'sched_getaffinity', lambda _: range(os.cpu_count() or 1))(0)) + 1)")
# PYTHONDONTWRITEBYTECODE= (empty: unset for Python): each module the suite imports (the
# project's and the environment's, which pip left uncompiled) is compiled once, at its first
# import, and its .pyc kept in __pycache__; with the variable set (as some machines set it),
# every worker and every process a test starts would compile them again, every time.
test: $(VENV)/.dev $(VENV)/.bytecode
	$(BIN)/ruff check .
	PYTHONDONTWRITEBYTECODE= OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q -n $(WORKERS) --dist loadfile

# The CUDA tests (each compares its results with the CPU's) on a machine with an NVIDIA GPU: the
# CUDA wheel of the same torch goes into its own environment, never into $(VENV).
GPU_VENV ?= .venv-gpu
TORCH_CUDA_INDEX ?= https://download.pytorch.org/whl/cu126
CUDA_TESTS := tests/test_cuda.py tests/test_features.py tests/test_pool_trajectories.py tests/test_posterior_population.py
test-gpu:
	@command -v nvidia-smi >/dev/null && nvidia-smi -L >/dev/null 2>&1 || { echo "error: make test-gpu needs an NVIDIA GPU (nvidia-smi finds none)" >&2; exit 2; }
	test -x $(GPU_VENV)/bin/python || $(PYTHON) -m venv $(GPU_VENV)
	$(GPU_VENV)/bin/pip install -q "$(TORCH)" --index-url $(TORCH_CUDA_INDEX)
	$(GPU_VENV)/bin/pip install -q -e ".[dev]"
	$(GPU_VENV)/bin/python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'error: the CUDA wheel sees no GPU')"
	OMP_NUM_THREADS=1 $(GPU_VENV)/bin/python -m pytest -q $(CUDA_TESTS) -k cuda

lint: $(VENV)/.dev
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

bench: $(VENV)/.dev
	$(BIN)/python benchmarks/run_all.py

# The documentation site (MkDocs + Material + mkdocstrings) into site/; warnings are errors.
docs: $(VENV)/.dev
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict -d site

clean:
	rm -rf $(VENV) $(GPU_VENV) build site *.egg-info .pytest_cache
