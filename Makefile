# Two commands for a newcomer:  `make demo` (set up + run the small built-in demo), `make test` (the test suite).
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
EXTRAS ?= dev,towers
TEST_EXTRAS := dev,openx,ray,towers
export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE ?= 1

.PHONY: setup setup-test demo test test-slow test-numerics lint bench clean-demo

# torch first: the CPU build on these machines (`pip install torch==2.13.0`); a GPU user who installed their
# own torch into .venv keeps it (the project's `torch>=2.1` range is then already satisfied).
$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(VENV)/.installed-%: pyproject.toml | $(BIN)/python
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[$*]'
	touch $@

setup: $(VENV)/.installed-$(EXTRAS)
setup-test: $(VENV)/.installed-$(TEST_EXTRAS)

demo: setup
	$(BIN)/python -m pipelines demo

test: setup-test
	$(BIN)/ruff check .
	$(BIN)/pytest -q

test-slow: setup-test
	$(BIN)/pytest -q -m slow

lint: setup
	$(BIN)/ruff check .

# the -m numerics tests under other CPU kernels and thread counts (what .ci/run does after `make test`)
test-numerics: setup-test
	bash .ci/other-kernels
