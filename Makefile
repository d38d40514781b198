# mmx-bench: every target bootstraps .venv on first use.
#   make table2            the paper's Table II (PROFILE=cpu by default)
#   make test              the test suite (CI runs make check: ruff, then this)
# Variables: PROFILE (tiny | cpu | paper), SEEDS ("0 1 2"), DATA (a dataset folder),
# LAUNCH (prefix for every stage, drive and robustness command, e.g. "srun --gres=gpu:1"), TABLE_LAUNCH
# (the same for the table and report commands), MMX_THREADS
# (torch threads per stage; use 1 with make -j2), MLFLOW_TRACKING_URI (default
# sqlite:///mlflow.db), TORCH_SPEC (the torch to install), TEST_WORKERS (pytest processes, 2).

PROFILE ?= cpu
SEEDS ?= 0
PYTHON ?= python3
VENV ?= .venv
# The pinned CPU build (lies on this machine's disk). GPU users: see the README.
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
STAMP := $(VENV)/.mmx-installed
PORT ?= 5000

# DATA=DIR trains on a user's dataset; results then go to results/<profile>-<folder>.
# Generated things; tests point these at temporary folders.
export MMX_RUNS_DIR ?= $(CURDIR)/runs
export MMX_DATA_DIR ?= $(CURDIR)/data
export MMX_RESULTS_DIR ?= $(CURDIR)/results

ifdef DATA
DATA_DIR := $(DATA)
TAG := $(PROFILE)-$(notdir $(abspath $(DATA)))
DATA_FLAG := --data $(DATA)
else
DATA_DIR := $(MMX_DATA_DIR)/$(PROFILE)
TAG := $(PROFILE)
DATA_FLAG :=
endif
DATASET := $(DATA_DIR)/manifest.json
# Only a simulated dataset can be driven (an imported recording has no world to drive in): on one, the
# claims wait for the drive runs they judge; on an imported recording they table without them.
SIMULATED := $(if $(DATA),$(shell grep -qs '"generator": *"mmx_bench.sim"' $(DATASET) && echo yes),yes)
# a drive is redone when the profile's drive settings may have changed
PROFILE_FILE := $(CURDIR)/experiments/profiles/$(PROFILE).yaml
# robustness is measured again when the corruptions change
CORRUPTIONS_FILE := $(CURDIR)/mmx_bench/robust/corruptions.py
RUNS := $(MMX_RUNS_DIR)/$(TAG)
STAGE_CMD = $(LAUNCH) $(PY) -m mmx_bench train $(1) --profile $(PROFILE) --seed $* --matrix-seeds "$(SEEDS)" $(DATA_FLAG)
DRIVE_CMD = $(LAUNCH) $(PY) -m mmx_bench drive-net $(1) --profile $(PROFILE) --seed $* $(DATA_FLAG)
ROBUSTNESS_CMD = $(LAUNCH) $(PY) -m mmx_bench robustness-net $(1) --profile $(PROFILE) --seed $* $(DATA_FLAG)
TABLE_CMD = $(TABLE_LAUNCH) $(PY) -m mmx_bench $(1) --profile $(PROFILE) --seeds "$(SEEDS)" $(DATA_FLAG)

export PYTHONHASHSEED := 0
export MMX_THREADS

.DEFAULT_GOAL := help
.PHONY: help setup test test-fast check lint flops bench data matrix table1 table2 table3 figures smoke ui matrix-rules \
	ablations table-ablations table-precision walltime fitness diagnose claims drive robustness register report results \
	status
.DELETE_ON_ERROR:
# Finished stages and the dataset are never remade as intermediates.
.SECONDARY:

help: ## list the targets
	@grep -hE '^[a-zA-Z0-9_-]+:.*## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*## "}; {printf "  make %-16s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "setup: installing $(TORCH_SPEC) and the suite into $(VENV) (first run only, about 2 minutes)"
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -c constraints.txt -e ".[dev]"
	@touch $@

setup: $(STAMP) ## create .venv and install the suite (automatic for every target)

# TEST_WORKERS pytest-xdist processes; --dist loadfile keeps each test file on one worker, so the tiny
# end-to-end run (one module fixture) is built once while the other files run beside it (README, Tests).
TEST_WORKERS ?= 2
PYTEST := $(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile

test: $(STAMP) ## run the whole test suite, the tiny end-to-end run included (CI: make check); lists the slowest tests
	$(PYTEST) --durations=15

test-fast: $(STAMP) ## the quick inner loop: tests not marked slow
	$(PYTEST) -m "not slow"

lint: $(STAMP) ## ruff
	$(VENV)/bin/ruff check mmx_bench tests experiments

check: lint test ## what CI runs (.ci/run): ruff, then the whole test suite

flops: $(STAMP) ## Table III FLOPs with fvcore -> results/flops.{csv,md}, runs in MLflow mmx-flops
	$(PY) -m mmx_bench flops

bench: $(STAMP) ## latency and throughput by batch size: eager, optimized, ONNX Runtime -> results/bench.*, bench_batch.png
	$(PY) -m mmx_bench bench $(BENCH_ARGS)

data: $(DATASET) ## simulate the PROFILE's dataset into data/PROFILE

ifdef DATA
$(DATASET):
	@echo "DATA=$(DATA): no manifest.json there; import your recordings into the dataset format first (README)" >&2; exit 2
else
$(DATASET): | $(STAMP)
	$(PY) -m mmx_bench data simulate --profile $(PROFILE) --out $(DATA_DIR)
endif

# Used by experiments/matrix.mk's prerequisites, so defined before it is read.
stages_for = $(foreach s,$(SEEDS),$(foreach st,$(1),$(RUNS)/seed$(s)/$(st).pt))
# The clean-trained baseline and the schedule-sufficiency checks (*_2x) run on the first seed
# unless CHECK_SEEDS says otherwise; the reference networks on every seed of SEEDS (make fitness).
CHECK_SEEDS ?= $(firstword $(SEEDS))
FITNESS_STAGES := lidar_only single_camera three_cameras windows
# (every check but the precision one, which table-precision reads on every seed; '=': CHECKS_STAGES comes with
# experiments/matrix.mk, read below, and is expanded only where the fitness rule uses this)
CHECK_STAGES = $(filter-out baseline_fp32,$(CHECKS_STAGES))

# The stage rules, drive and robustness rules, and the reports (table1 ... robustness, walltime): generated.
include experiments/matrix.mk

matrix: $(call stages_for,$(MATRIX_STAGES)) ## train and evaluate every stage and network (PROFILE, SEEDS)

ablations: $(call stages_for,$(ABLATIONS_STAGES)) ## the paper's ablations (section IV-D) as extra stages (PROFILE, SEEDS)

register: $(call stages_for,$(MATRIX_STAGES)) ## every trained network as an MLflow model; MMEN, BL, NG, SD in the registry as mmx-PROFILE-<network>
	$(call TABLE_CMD,register)

# Everything results/PROFILE/ holds, one step after the other so that `make -j2` runs each step's stages in
# parallel but never a report before its runs (hours on the cpu profile; every step resumes). `register`
# reopens each training run to log its model, so it runs alone: a report beside it would miss those runs.
# `walltime` lists every finished stage, so it comes after the last ones (table-precision's baseline_fp32).
# An imported recording is not driven (it has no world to drive in).
results: ## the data's fitness, the matrix, every table and figure, drive, robustness, the ablations, the report (PROFILE, SEEDS)
	$(MAKE) flops fitness
	$(MAKE) matrix
	$(MAKE) table1 table2 table3 figures diagnose $(if $(SIMULATED),drive) robustness
	$(MAKE) ablations
	$(MAKE) table-ablations table-precision claims
	$(MAKE) walltime
	$(MAKE) register
	$(MAKE) report

# The tiny commands spend most of their time importing torch, Lightning and MLflow: the smoke runs its
# stage, drive, robustness and table commands in forks of one warm process (mmx_bench/warm/), which
# lives as long as this recipe's shell.
WARM_SOCKET := $(MMX_RUNS_DIR)/warm-smoke.sock
WARM_RUN := $(PY) -m mmx_bench.warm run $(WARM_SOCKET)
WARM := LAUNCH="$(WARM_RUN)" TABLE_LAUNCH="$(WARM_RUN)"
smoke: $(STAMP) ## the whole matrix, the ablations and every table and figure on PROFILE=tiny
	mkdir -p $(MMX_RUNS_DIR) && $(PY) -m mmx_bench.warm start $(WARM_SOCKET) && \
	$(MAKE) PROFILE=tiny SEEDS=0 $(WARM) table1 table2 table3 figures table-ablations table-precision \
		fitness diagnose drive robustness claims && \
	$(MAKE) PROFILE=tiny SEEDS=0 $(WARM) walltime && \
	$(MAKE) PROFILE=tiny SEEDS=0 $(WARM) register && \
	$(MAKE) PROFILE=tiny SEEDS=0 $(WARM) report

# make status: what `make STATUS_OF` (default results) has finished and has left, from make's own dry run.
# A dry run still runs the recipe lines that call $(MAKE), so the targets whose recipes do more than call
# make (smoke starts a server; status would call itself) are refused.
STATUS_OF ?= results
JOBS ?= 2
status: $(STAMP) ## what make STATUS_OF (default results) has finished and has left, and about how long the rest takes (PROFILE, SEEDS, JOBS)
	@case " $(STATUS_OF) " in *" smoke "*|*" status "*|*" check "*|*" test "*) \
		echo "make status: STATUS_OF=$(STATUS_OF): expected targets that train or report (results, matrix, table2 ...)" >&2; \
		exit 2;; esac
	@plan=$$(mktemp) && trap 'rm -f "$$plan"' EXIT && trap 'rm -f "$$plan"; exit 130' INT TERM HUP && \
	$(MAKE) --no-print-directory -n $(STATUS_OF) LAUNCH= TABLE_LAUNCH= > "$$plan" && \
	$(PY) -m mmx_bench status --plan "$$plan" --profile $(PROFILE) --seeds "$(SEEDS)" --jobs $(JOBS) $(DATA_FLAG)

ui: $(STAMP) ## the MLflow UI on 127.0.0.1:PORT over the same store, with links to the runs tables
	$(PY) -m mmx_bench ui --port $(PORT)

matrix-rules: $(STAMP) ## regenerate experiments/matrix.mk from the stage files of experiments/
	$(PY) -m mmx_bench matrix-rules
