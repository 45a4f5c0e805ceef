# Two entry points for a fresh machine:  `make demo`  and  `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup system-deps demo demo-toy test bench clean

# The CPU build of torch 2.13.0 is installed first and on its own, so that nothing can
# resolve torch to a multi-GB CUDA build.
$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[test,postgres,dashboard]'
	touch $@

setup: $(BIN)/.installed

# System packages the tests need: Chromium and its driver for the MLflow UI test, and a C++
# compiler and Python's headers for torch.compile's CPU kernels (the compiled step's tests). Needs root; does
# nothing when all are there.
system-deps:
	@if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1 \
	    || ! command -v g++ >/dev/null 2>&1 \
	    || ! $(PYTHON) -c "import os, sysconfig; assert os.path.exists(os.path.join(sysconfig.get_paths()['include'], 'Python.h'))" 2>/dev/null; then \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver g++ python3-dev >/dev/null; fi

# The main job: a short alpha sweep on HalfCheetahVel's built-in dataset (built first, ~30 s),
# 4 jobs, 2 at a time (~15-25 minutes on 2 cores), then its Table 4 from MLflow (./mlflow.db).
demo: setup
	$(BIN)/aegis sweep sweeps/demo-alpha.toml
	$(BIN)/aegis table --experiment demo-alpha --by alpha --paper
	@echo "Browse every run in the MLflow UI:  $(BIN)/aegis ui"

# A minute: the critics on appendix C's two-state MDP against the exact fixed point.
demo-toy: setup
	$(BIN)/aegis train --preset toy --task toy-two-state --threads 1

# Two pytest-xdist workers: the tests run torch on one thread, and many of them wait on child
# processes, so two at a time fill CI's 2 cores (tests/conftest.py groups them by file).
TEST_WORKERS ?= 2
test: setup system-deps
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

bench: setup
	$(BIN)/python benchmarks/train_step.py
	$(BIN)/python benchmarks/evaluate.py
	$(BIN)/python benchmarks/sweep.py
	$(BIN)/python benchmarks/job_time.py

clean:
	rm -rf $(VENV) .pytest_cache
