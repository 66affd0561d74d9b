# Two entry points, both self-contained on a fresh machine (Python 3.11, pip, make, git):
#   make run   - create .venv if absent, then fly Case 2 with its recording
#   make test  - create .venv if absent, then lint and run the whole suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= runs/case2
SCENARIO ?= case2

.PHONY: run test lint format bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	$(BIN)/python -m dcuav.uav.planner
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

clean:
	rm -rf $(VENV) runs .pytest_cache
