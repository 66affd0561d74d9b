# One scenario with docker compose: a Zenoh router (the official image, at the version of the
# Python library), the GCU, the logger and the UAVs, each service a Zenoh *client* of the router
# (multicast scouting does not cross Docker's bridge network, so every endpoint is explicit).
#
#   mkdir -p runs                  # owned by you: the GCU and the logger write into it
#   cp .env.example .env           # optional: the scenario, the UAV ids, your uid/gid
#   docker compose up --build --exit-code-from gcu
#
# summary.json, run.json and recording.rrd land in ./runs/<scenario>/ on the host. The stack
# ends when the scenario ends, with the GCU's exit code (0 only if the run is ok).
# A multi-UAV scene (up to four UAVs): profile "multi" adds uav2..uav4 (see .env.example).
#
# Signals: the router runs under an init (zenohd installs no SIGTERM handler, and as PID 1 it
# would ignore `docker compose stop` for the whole grace period). The dcuav services handle
# SIGTERM while they work (a clean stop, exit 130) and ignore it once their run is over, so
# compose stopping the stack because another service ended first cannot turn the GCU's exit 0
# into 143.
#
# Authentication: the services run with --insecure (anyone on the stack's network may talk to
# them) until the stack gets per-container credentials from `dcuav auth` (issue 18); `dcuav run`
# authenticates every process of a run by itself.
#
# Written in a strict YAML subset (block mappings, one-line ["..."] lists of strings, no
# anchors, no block lists) so that tests/test_compose.py reads it without PyYAML and runs each
# service's command, with its environment, as a local process.

name: dcuav

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/[::]:7447", "--no-multicast-scouting"]
    init: true

  gcu:
    build: .
    image: dcuav:0.1.0
    depends_on: ["router"]
    user: "${DCUAV_UID:-1000}:${DCUAV_GID:-1000}"
    environment:
      DCUAV_ZENOH_MODE: client
      DCUAV_ZENOH_CONNECT: tcp/router:7447
    volumes: ["./runs:/runs"]
    command: ["gcu", "${DCUAV_SCENARIO:-case2}", "--allow-remote", "--insecure", "--expect-recorder", "--out", "/runs/${DCUAV_SCENARIO:-case2}"]

  logger:
    build: .
    image: dcuav:0.1.0
    depends_on: ["router"]
    user: "${DCUAV_UID:-1000}:${DCUAV_GID:-1000}"
    environment:
      DCUAV_ZENOH_MODE: client
      DCUAV_ZENOH_CONNECT: tcp/router:7447
    volumes: ["./runs:/runs"]
    command: ["record", "${DCUAV_SCENARIO:-case2}", "--allow-remote", "--insecure", "--out", "/runs/${DCUAV_SCENARIO:-case2}/recording.rrd"]

  uav1:
    build: .
    image: dcuav:0.1.0
    depends_on: ["router"]
    environment:
      DCUAV_ZENOH_MODE: client
      DCUAV_ZENOH_CONNECT: tcp/router:7447
    command: ["uav", "${DCUAV_SCENARIO:-case2}", "--id", "${DCUAV_UAV1_ID:-uav1}", "--allow-remote", "--insecure"]

  uav2:
    build: .
    image: dcuav:0.1.0
    profiles: ["multi"]
    depends_on: ["router"]
    environment:
      DCUAV_ZENOH_MODE: client
      DCUAV_ZENOH_CONNECT: tcp/router:7447
    command: ["uav", "${DCUAV_SCENARIO:-case2}", "--id", "${DCUAV_UAV2_ID:-uav2}", "--allow-remote", "--insecure"]

  uav3:
    build: .
    image: dcuav:0.1.0
    profiles: ["multi"]
    depends_on: ["router"]
    environment:
      DCUAV_ZENOH_MODE: client
      DCUAV_ZENOH_CONNECT: tcp/router:7447
    command: ["uav", "${DCUAV_SCENARIO:-case2}", "--id", "${DCUAV_UAV3_ID:-uav3}", "--allow-remote", "--insecure"]

  uav4:
    build: .
    image: dcuav:0.1.0
    profiles: ["multi"]
    depends_on: ["router"]
    environment:
      DCUAV_ZENOH_MODE: client
      DCUAV_ZENOH_CONNECT: tcp/router:7447
    command: ["uav", "${DCUAV_SCENARIO:-case2}", "--id", "${DCUAV_UAV4_ID:-uav4}", "--allow-remote", "--insecure"]
