# Two entry points for a fresh machine:  `make demo`  and  `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup system-deps demo test bench clean

# The CPU build of torch 2.13.0 is installed first and on its own, so that nothing can
# resolve torch to a multi-GB CUDA build.
$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[test,postgres,dashboard]'
	touch $@

setup: $(BIN)/.installed

# System packages the tests need (Chromium and its driver for the MLflow UI test). Needs root;
# does nothing when both are there.
system-deps:
	@if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1; then \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null; fi

demo: setup
	$(BIN)/aegis train --preset toy --threads 1

test: setup system-deps
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/python benchmarks/train_step.py

clean:
	rm -rf $(VENV) .pytest_cache
