# cosim-milling on one Zenoh network: a router, the master, the robot and the workpiece, one image.
#
#   docker compose up --build --exit-code-from master
#
# runs scenarios/short.toml (0.45 s simulated at h = 2e-4 s, ~10 s), writes ./runs/demo/ (timeseries.npy,
# iterations.npy, summary.json, run.mcap) and exits with the master's status: 0 run complete,
# 1 aborted (a participant or the router lost), 2 bad input. Every setting is an environment
# variable with a default (docs/deployment.md lists them), e.g.
#   COSIM_RUN=paper COSIM_SCENARIO=scenarios/paper.toml COSIM_SET="cosim.macro_step_s=1e-4" \
#     docker compose up --build --exit-code-from master
# tests/test_deploy.py validates this file with the real Compose implementation and starts each
# service's command with its environment in its own network namespace.
name: cosim-milling

x-image: &image
  image: ${COSIM_IMAGE:-cosim-milling:latest}
  build:
    context: .
    # without a registry or behind a TLS-intercepting proxy (docs/deployment.md, "Offline"):
    # COSIM_PYTHON_IMAGE=<the image deploy/base-image.sh made> COSIM_BUILD_NETWORK=host DOCKER_BUILDKIT=0
    network: ${COSIM_BUILD_NETWORK:-default}
    args:
      PYTHON_IMAGE: ${COSIM_PYTHON_IMAGE:-python:3.11-slim}
      EXTRAS: ${COSIM_EXTRAS:-}
      WITH_VIEWER: ${COSIM_WITH_VIEWER:-0}
  init: true
  restart: "no"
  # the run's key (cosim auth): every service reads it from /run/secrets/cosim_key
  secrets: [cosim_key]

x-zenoh-env: &zenoh-env
  COSIM_RUN: ${COSIM_RUN:-demo}
  COSIM_KEY_FILE: /run/secrets/cosim_key
  # Zenoh user/password from the key: strangers cannot even link (docs/protocol.md, "Trust")
  COSIM_ZENOH_AUTH: ${COSIM_ZENOH_AUTH:-1}
  COSIM_LEASE_S: ${COSIM_LEASE_S:-3}
  COSIM_TLS_CA: ${COSIM_TLS_CA:-}
  COSIM_TLS_CERT: ${COSIM_TLS_CERT:-}
  COSIM_TLS_KEY: ${COSIM_TLS_KEY:-}
  COSIM_TLS_MTLS: ${COSIM_TLS_MTLS:-0}

x-node-env: &node-env
  <<: *zenoh-env
  COSIM_MODE: ${COSIM_MODE:-client}
  COSIM_CONNECT: ${COSIM_CONNECT:-tcp/router:7447}
  # peer mode only: where a node listens for the others (e.g. tcp/0.0.0.0:7448); unset, they meet
  # through the router alone
  COSIM_LISTEN: ${COSIM_NODE_LISTEN:-}

# master, robot and workpiece
x-node: &node
  <<: *image
  healthcheck:
    # healthy once this container holds a TCP connection to the router
    test: ["CMD", "python", "-m", "cosim.health", "connected"]
    interval: 2s
    timeout: 5s
    retries: 30
    start_period: 5s
  depends_on:
    router:
      condition: service_healthy

services:
  router:
    <<: *image
    command: ["cosim", "router"]
    environment:
      <<: *zenoh-env
      COSIM_LISTEN: ${COSIM_ROUTER_LISTEN:-tcp/0.0.0.0:7447}
    ports:
      # nodes on other hosts connect here; COSIM_ROUTER_PUBLISH=0.0.0.0:7447 opens it to the network
      - "${COSIM_ROUTER_PUBLISH:-127.0.0.1:7447}:7447"
    healthcheck:
      test: ["CMD", "python", "-m", "cosim.health", "listening"]
      interval: 2s
      timeout: 5s
      retries: 30
      start_period: 5s

  robot:
    <<: *node
    command: ["cosim", "robot"]
    environment:
      <<: *node-env

  workpiece:
    <<: *node
    command: ["cosim", "workpiece"]
    environment:
      <<: *node-env
      # peer mode: the workpiece also connects to the robot itself (e.g. tcp/router:7447,tcp/robot:7448);
      # behind the door, peers that meet by Zenoh's gossip alone fail to link now and then (docs/deployment.md)
      COSIM_CONNECT: ${COSIM_WORKPIECE_CONNECT:-${COSIM_CONNECT:-tcp/router:7447}}

  master:
    <<: *node
    command: ["cosim", "master", "--quiet"]
    # the output belongs to you, not to the image's user (COSIM_UID=$(id -u) COSIM_GID=$(id -g))
    user: "${COSIM_UID:-1000}:${COSIM_GID:-1000}"
    environment:
      <<: *node-env
      COSIM_SCENARIO: ${COSIM_SCENARIO:-scenarios/short.toml}
      # the demo's macro step (2250 steps); COSIM_SET= (empty) runs the scenario as written
      COSIM_SET: ${COSIM_SET-cosim.macro_step_s=2e-4}
      COSIM_OUT: /runs/${COSIM_RUN:-demo}
      COSIM_RECORD: /runs/${COSIM_RUN:-demo}/run.mcap
    volumes:
      - ${COSIM_OUT_DIR:-./runs}:/runs
    depends_on:
      router:
        condition: service_healthy
      robot:
        condition: service_healthy
      workpiece:
        condition: service_healthy

secrets:
  cosim_key:
    # made once with `cosim key runs/run.key` (readable by the image's user, uid 1000); COSIM_KEY
    # names another file
    file: ${COSIM_KEY:-./runs/run.key}
