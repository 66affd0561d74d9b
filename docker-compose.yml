# One scenario with docker compose: a Zenoh router, the GCU, the logger and the UAVs, each in its
# own container of the project's images, built from the Dockerfile: dcuav-flight:0.1.0 (target
# flight, built by the router service: numba and the compiled kernels) for the router, the GCU
# and the UAVs, and dcuav:0.1.0 (the recording image: Rerun and no numba, built by the logger
# service) for the logger.
# Every dcuav service is a Zenoh *client* of the router (multicast scouting does not cross
# Docker's bridge network, so every endpoint is explicit).
#
#   mkdir -p runs secrets                                    # owned by you
#   cp .env.example .env                                     # optional: scenario, UAV ids, uid
#   docker compose build
#   docker run --rm -u "$(id -u):$(id -g)" -v "$PWD/secrets:/secrets" dcuav:0.1.0 \
#     auth case2 --out /secrets/case2                        # or: dcuav auth case2 --out ...
#   docker compose up --exit-code-from gcu
#
# `make compose [SCENARIO=crossing]` does all of it, and works without a registry (it builds
# the base image with debootstrap and installs the wheels made on the host: docs/compose.md).
# summary.json, run.json and recording.rrd land in ./runs/<scenario>/ on the host. The stack
# ends when the scenario ends, with the GCU's exit code (0 only if the run is ok).
# A multi-UAV scene (up to four UAVs): profile "multi" adds uav2..uav4 (see .env.example).
#
# Who may say what: `dcuav auth` writes a password per role (gcu, recorder, each UAV id), the
# dictionary users.txt and the access control acl.json5 into ./secrets/<scenario>/. Each
# container gets only its own file, mounted read-only under /run/secrets/dcuav; the router gets
# the dictionary and the ACL and enforces them (a client without valid credentials is refused,
# a message outside its role's rights dropped). Mutual TLS between the containers:
# docker/compose.tls.yml (docs/compose.md). The official router image instead of `dcuav
# router`: docker/compose.zenohd.yml.
#
# Every container runs as the host user (DCUAV_UID:DCUAV_GID, so that it owns what it writes
# in ./runs and can read its 0600 credentials), with no capabilities and no-new-privileges.
# Health: `dcuav health` (the image's HEALTHCHECK): the router listens, the others hold a
# connection to it.
#
# Signals: every service runs under an init and handles SIGTERM while it works (a clean stop:
# the router 0, the others 130) and ignores it once its run is over, so compose stopping the
# stack because another service ended first cannot turn the GCU's exit 0 into 143.
#
# Written in a strict YAML subset (block mappings, one-line ["..."] lists of strings, no
# anchors, no block lists) so that tests/test_compose.py reads it without PyYAML and runs each
# service's command, with its environment, as a local process.

services:
  router:
    build:
      context: .
      target: flight
      args:
        BASE_IMAGE: "${DCUAV_BASE_IMAGE:-python:3.11-slim}"
        PIP_INSTALL_ARGS: "${DCUAV_PIP_INSTALL_ARGS:-}"
    image: dcuav-flight:0.1.0
    init: true
    user: "${DCUAV_UID:-1000}:${DCUAV_GID:-1000}"
    cap_drop: ["ALL"]
    security_opt: ["no-new-privileges:true"]
    environment:
      DCUAV_ZENOH_LISTEN: "tcp/[::]:7447"
    volumes: ["${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/users.txt:/run/secrets/dcuav/users.txt:ro", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/acl.json5:/run/secrets/dcuav/acl.json5:ro"]
    command: ["router", "--allow-remote", "--auth", "/run/secrets/dcuav"]

  gcu:
    image: dcuav-flight:0.1.0
    depends_on: ["router"]
    init: true
    user: "${DCUAV_UID:-1000}:${DCUAV_GID:-1000}"
    cap_drop: ["ALL"]
    security_opt: ["no-new-privileges:true"]
    environment:
      DCUAV_ZENOH_MODE: client
      DCUAV_ZENOH_CONNECT: tcp/router:7447
    volumes: ["${DCUAV_RUNS:-./runs}:/runs", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/gcu.json:/run/secrets/dcuav/gcu.json:ro"]
    command: ["gcu", "${DCUAV_SCENARIO:-case2}", "--allow-remote", "--auth", "/run/secrets/dcuav", "--expect-recorder", "--out", "/runs/${DCUAV_SCENARIO:-case2}"]

  logger:
    build:
      context: .
      args:
        BASE_IMAGE: "${DCUAV_BASE_IMAGE:-python:3.11-slim}"
        PIP_INSTALL_ARGS: "${DCUAV_PIP_INSTALL_ARGS:-}"
    image: dcuav:0.1.0
    depends_on: ["router"]
    init: true
    user: "${DCUAV_UID:-1000}:${DCUAV_GID:-1000}"
    cap_drop: ["ALL"]
    security_opt: ["no-new-privileges:true"]
    environment:
      DCUAV_ZENOH_MODE: client
      DCUAV_ZENOH_CONNECT: tcp/router:7447
    volumes: ["${DCUAV_RUNS:-./runs}:/runs", "${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/recorder.json:/run/secrets/dcuav/recorder.json:ro"]
    command: ["record", "${DCUAV_SCENARIO:-case2}", "--allow-remote", "--auth", "/run/secrets/dcuav", "--out", "/runs/${DCUAV_SCENARIO:-case2}/recording.rrd"]

  uav1:
    image: dcuav-flight:0.1.0
    depends_on: ["router"]
    init: true
    user: "${DCUAV_UID:-1000}:${DCUAV_GID:-1000}"
    cap_drop: ["ALL"]
    security_opt: ["no-new-privileges:true"]
    environment:
      DCUAV_ZENOH_MODE: client
      DCUAV_ZENOH_CONNECT: tcp/router:7447
    volumes: ["${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/${DCUAV_UAV1_ID:-uav1}.json:/run/secrets/dcuav/${DCUAV_UAV1_ID:-uav1}.json:ro"]
    command: ["uav", "${DCUAV_SCENARIO:-case2}", "--id", "${DCUAV_UAV1_ID:-uav1}", "--allow-remote", "--auth", "/run/secrets/dcuav"]

  uav2:
    image: dcuav-flight:0.1.0
    profiles: ["multi"]
    depends_on: ["router"]
    init: true
    user: "${DCUAV_UID:-1000}:${DCUAV_GID:-1000}"
    cap_drop: ["ALL"]
    security_opt: ["no-new-privileges:true"]
    environment:
      DCUAV_ZENOH_MODE: client
      DCUAV_ZENOH_CONNECT: tcp/router:7447
    volumes: ["${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/${DCUAV_UAV2_ID:-uav2}.json:/run/secrets/dcuav/${DCUAV_UAV2_ID:-uav2}.json:ro"]
    command: ["uav", "${DCUAV_SCENARIO:-case2}", "--id", "${DCUAV_UAV2_ID:-uav2}", "--allow-remote", "--auth", "/run/secrets/dcuav"]

  uav3:
    image: dcuav-flight:0.1.0
    profiles: ["multi"]
    depends_on: ["router"]
    init: true
    user: "${DCUAV_UID:-1000}:${DCUAV_GID:-1000}"
    cap_drop: ["ALL"]
    security_opt: ["no-new-privileges:true"]
    environment:
      DCUAV_ZENOH_MODE: client
      DCUAV_ZENOH_CONNECT: tcp/router:7447
    volumes: ["${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/${DCUAV_UAV3_ID:-uav3}.json:/run/secrets/dcuav/${DCUAV_UAV3_ID:-uav3}.json:ro"]
    command: ["uav", "${DCUAV_SCENARIO:-case2}", "--id", "${DCUAV_UAV3_ID:-uav3}", "--allow-remote", "--auth", "/run/secrets/dcuav"]

  uav4:
    image: dcuav-flight:0.1.0
    profiles: ["multi"]
    depends_on: ["router"]
    init: true
    user: "${DCUAV_UID:-1000}:${DCUAV_GID:-1000}"
    cap_drop: ["ALL"]
    security_opt: ["no-new-privileges:true"]
    environment:
      DCUAV_ZENOH_MODE: client
      DCUAV_ZENOH_CONNECT: tcp/router:7447
    volumes: ["${DCUAV_SECRETS:-./secrets}/${DCUAV_SCENARIO:-case2}/${DCUAV_UAV4_ID:-uav4}.json:/run/secrets/dcuav/${DCUAV_UAV4_ID:-uav4}.json:ro"]
    command: ["uav", "${DCUAV_SCENARIO:-case2}", "--id", "${DCUAV_UAV4_ID:-uav4}", "--allow-remote", "--auth", "/run/secrets/dcuav"]
