#!/bin/sh
# `make compose`: one scenario flown by the compose stack on a machine without a registry.
#
#   docker/compose.sh SCENARIO [compose up arguments...]
#
# 1. the base image (docker/build-base.sh: debootstrap, once; skipped when the engine has it)
#    and the wheelhouse (docker/wheels, made by `make wheels` before this script runs);
# 2. fresh credentials for the scenario's roles in ./secrets/SCENARIO/ (`dcuav auth`, the host's
#    .venv), owned by you, mode 0600;
# 3. the README's launch, `docker compose up --build --exit-code-from gcu` (docker-compose if
#    the compose plugin is not installed), with the scenario's UAV ids and profile, as you
#    (DCUAV_UID/DCUAV_GID = your uid/gid), the project image on the local base and wheels;
# 4. `down` (containers and network removed; the images stay cached), whatever happened.
# Exits with the GCU's exit code (0: the run is ok). Environment: COMPOSE_PROJECT_NAME
# (default dcuav), DCUAV_RUNS and DCUAV_SECRETS (the host folders of the runs and of the
# credentials, default ./runs and ./secrets), DCUAV_BASE_IMAGE (default dcuav-base:bookworm),
# PYTHON (default .venv/bin/python), DCUAV_TLS (non-empty: mutual TLS between the containers,
# docker/compose.tls.yml, with certificates from docker/make-tls.sh).
set -eu
SCENARIO=${1:?usage: docker/compose.sh SCENARIO [compose up arguments]}
shift
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
DCUAV=$(dirname "$PYTHON")/dcuav
if docker compose version >/dev/null 2>&1; then COMPOSE="docker compose"; else COMPOSE=docker-compose; fi
export COMPOSE_PROJECT_NAME=${COMPOSE_PROJECT_NAME:-dcuav}
export DCUAV_BASE_IMAGE=${DCUAV_BASE_IMAGE:-dcuav-base:bookworm}
export DCUAV_PIP_INSTALL_ARGS="--no-index --find-links /wheels"
DCUAV_UID=$(id -u)
DCUAV_GID=$(id -g)
export DCUAV_UID DCUAV_GID
settings=$("$PYTHON" docker/compose_env.py "$SCENARIO") || exit 2
eval "export $(echo "$settings" | tr '\n' ' ')"
docker/build-base.sh "$DCUAV_BASE_IMAGE"
export DCUAV_RUNS=${DCUAV_RUNS:-./runs}
export DCUAV_SECRETS=${DCUAV_SECRETS:-./secrets}
mkdir -p "$DCUAV_RUNS" "$DCUAV_SECRETS"
"$DCUAV" auth "$SCENARIO" --out "$DCUAV_SECRETS/$SCENARIO" >/dev/null
if [ -n "${DCUAV_TLS:-}" ]; then  # mutual TLS between the containers: docker/compose.tls.yml
    PYTHON=$PYTHON docker/make-tls.sh "$SCENARIO" "$DCUAV_SECRETS/$SCENARIO/tls" >/dev/null
    export COMPOSE_FILE=docker-compose.yml:docker/compose.tls.yml
fi
down() { $COMPOSE down --remove-orphans --timeout 10 >/dev/null 2>&1 || true; }
trap 'down; exit 130' INT TERM
echo "compose: $COMPOSE up --build --exit-code-from gcu (project $COMPOSE_PROJECT_NAME, scenario $SCENARIO${COMPOSE_PROFILES:+, profile $COMPOSE_PROFILES}${DCUAV_TLS:+, TLS})"
code=0
$COMPOSE up --build --exit-code-from gcu "$@" || code=$?
trap - INT TERM
down
echo "compose: the GCU exited $code; the run is in $DCUAV_RUNS/$SCENARIO/"
exit $code
