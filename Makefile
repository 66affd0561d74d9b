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

# make compose [SCENARIO=crossing]: the scenario flown by the compose stack on this machine's
# Docker engine, without a registry (docs/compose.md): the base image from debootstrap (once),
# the wheelhouse from the host's .venv, fresh credentials, then the README's
# `docker compose up --build --exit-code-from gcu`; ends with the GCU's exit code.
# make wheels: the wheelhouse only; make image: the base and project images only.
# make compose-clean: remove the images (the next make compose starts cold).
.PHONY: compose wheels image compose-clean
WHEELS := docker/wheels/.stamp
DCUAV_BASE_IMAGE ?= dcuav-base:bookworm
DOCKER_COMPOSE := $(shell docker compose version >/dev/null 2>&1 && echo "docker compose" || echo docker-compose)

$(WHEELS): pyproject.toml $(STAMP)
	$(BIN)/python -m pip freeze --exclude-editable > docker/wheels/constraints.txt
	$(BIN)/python -m pip wheel --quiet --wheel-dir docker/wheels \
		--constraint docker/wheels/constraints.txt . 'setuptools>=77'
	rm -f docker/wheels/dcuav-*.whl
	touch $@

wheels: $(WHEELS)

compose: $(WHEELS)
	docker/compose.sh $(SCENARIO)

image: $(WHEELS)
	docker/build-base.sh $(DCUAV_BASE_IMAGE)
	DCUAV_BASE_IMAGE=$(DCUAV_BASE_IMAGE) DCUAV_PIP_INSTALL_ARGS="--no-index --find-links /wheels" \
		$(DOCKER_COMPOSE) -p dcuav build

compose-clean:
	-docker rmi dcuav:0.1.0 dcuav-flight:0.1.0 $(DCUAV_BASE_IMAGE)
	-docker image prune --force --filter label=org.dcuav.stage >/dev/null
