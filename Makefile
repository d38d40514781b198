# mmx-bench: every target bootstraps .venv on first use.
#   make table2            the paper's Table II (PROFILE=cpu by default)
#   make test              the test suite (what CI runs)
# Variables: PROFILE (tiny | cpu | paper), SEEDS ("0 1 2"), DATA (a dataset folder),
# LAUNCH (prefix for every stage command, e.g. "srun --gres=gpu:1"),
# MLFLOW_TRACKING_URI (default sqlite:///mlflow.db), TORCH_SPEC (the torch to install).

PROFILE ?= cpu
PYTHON ?= python3
VENV ?= .venv
# The pinned CPU build (lies on this machine's disk). GPU users: see the README.
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
STAMP := $(VENV)/.mmx-installed
DATA_DIR ?= data/$(PROFILE)

export PYTHONHASHSEED := 0

.DEFAULT_GOAL := help
.PHONY: help setup test test-fast check lint flops data table2 ui clean-results

help: ## list the targets
	@grep -hE '^[a-zA-Z0-9_-]+:.*## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*## "}; {printf "  make %-14s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "setup: installing $(TORCH_SPEC) and the suite into $(VENV) (first run only, about 2 minutes)"
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -c constraints.txt -e ".[dev]"
	@touch $@

setup: $(STAMP) ## create .venv and install the suite (automatic for every target)

test: $(STAMP) ## run the whole test suite, the tiny end-to-end run included (CI)
	$(PY) -m pytest

test-fast: $(STAMP) ## the quick inner loop: tests not marked slow
	$(PY) -m pytest -m "not slow"

lint: $(STAMP) ## ruff
	$(VENV)/bin/ruff check mmx_bench tests

check: lint test ## ruff and the tests

flops: $(STAMP) ## Table III FLOPs with fvcore -> results/flops.{csv,md}, runs in MLflow mmx-flops
	$(PY) -m mmx_bench flops

data: $(STAMP) ## simulate the PROFILE's dataset into data/PROFILE
	$(PY) -m mmx_bench data simulate --profile $(PROFILE) --out $(DATA_DIR)

table2: $(STAMP) ## Table II (MSE per failure case) for PROFILE
	@echo "make table2: the training matrix is not built yet (issue 4); nothing was run." >&2; exit 2
