# Two entry points, both self-contained on a fresh machine (Python 3.11, pip, make, git):
#   make run   - create .venv if absent, then fly Case 2 with its recording
#                (make run SCENARIO=crossing: another scenario, into runs/crossing; OUT=DIR)
#   make test  - create .venv if absent, then lint and run the whole suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SCENARIO ?= case2
OUT ?= runs/$(SCENARIO)

.PHONY: run test lint format bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	$(BIN)/python -m dcuav.uav.planner_kernel  # compile the kernels now (says so), not in a run
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/dcuav run $(SCENARIO) --out $(OUT)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: $(STAMP)
	$(BIN)/dcuav bench planner

# make mutation: mutmut over the GCU's safety checks, in copies under build/mutation/ (the work
# tree is never mutated); report in build/mutation/report.md (docs/mutation.md).
# MUTATION_BUDGET_S (default 2100), MUTATION_SEED (1), MUTATION_JOBS (2).
.PHONY: mutation
mutation: $(STAMP)
	$(BIN)/python tools/mutation.py

clean:
	rm -rf $(VENV) runs .pytest_cache
