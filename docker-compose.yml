# concord as containers: one router, the plant, the tip leader, the recorder and
# N segment agents that claim their index from the plant (--index auto).
#
#   docker-compose build
#   docker-compose up -d --scale segment=5          # N = CONCORD_SEGMENTS (default 5) replicas
#   docker-compose logs -f plant
#   docker-compose down -v
#
# Every setting is an environment variable (shell or .env file): CONCORD_SEGMENTS,
# CONCORD_TARGET ("x,y,z"), CONCORD_GAIN, CONCORD_DURATION, CONCORD_MODE
# (lockstep|realtime), ... see docs/compose.md.  Unset or empty, a setting takes
# the process's default, the one every run takes (bus_config/defaults.py).  Everything but the
# router opens the client profile and connects to tcp/router:7447.  A run lands
# in its run directory, ${CONCORD_RUNS:-./runs}/${CONCORD_RUN:-compose}/: the
# recording run.mcap and the plant's result plant_result.json (concord report
# runs/compose).  The Rerun web viewer is opt-in:
#   CONCORD_RERUN=rerun+http://viewer:9876/proxy docker-compose --profile viewer up -d --scale segment=5
# Works with docker-compose 1.29 (compose v1) and docker compose v2.

x-image: &image ${CONCORD_IMAGE:-concord:latest}

x-bus: &bus
  CONCORD_PROFILE: ${CONCORD_PROFILE:-client}
  CONCORD_CONNECT: ${CONCORD_CONNECT:-tcp/router:7447}
  CONCORD_ROBOT: ${CONCORD_ROBOT:-}
  CONCORD_MODE: ${CONCORD_MODE:-}
  CONCORD_LOG: ${CONCORD_LOG:-INFO}

x-after-router: &after-router
  router:
    condition: service_healthy

services:
  router:
    image: *image
    build:
      context: .
      args:
        BASE_IMAGE: ${CONCORD_BASE_IMAGE:-python:3.11-slim}
        WHEELHOUSE: ${CONCORD_WHEELHOUSE:-}
        EXTRAS: ${CONCORD_EXTRAS:-}
    command: python -m bus_config.transport.router --listen tcp/0.0.0.0:7447
    environment:
      CONCORD_LOG: ${CONCORD_LOG:-INFO}
    # The bus is reachable from the host too (send a target, watch, record there).
    ports:
      - "${CONCORD_ROUTER_BIND:-127.0.0.1}:${CONCORD_ROUTER_PORT:-7447}:7447"
    healthcheck:
      # -S -I: no site packages, so the check that runs every second for the whole run costs little CPU
      test: ["CMD", "python", "-S", "-I", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1).close()"]
      interval: 1s
      timeout: 3s
      retries: 60

  plant:
    image: *image
    # Waits until all N slots are held, the leader is up and the recorder records
    # (or CONCORD_START_TIMEOUT s), then runs CONCORD_DURATION simulated seconds and exits.
    command:
      - sh
      - -c
      - mkdir -p "/runs/$${CONCORD_RUN}" && exec python -m plant --wait-recorder
    environment:
      <<: *bus
      CONCORD_SEGMENTS: ${CONCORD_SEGMENTS:-}
      CONCORD_SEGMENT_LENGTH: ${CONCORD_SEGMENT_LENGTH:-}
      CONCORD_INIT_BEND: ${CONCORD_INIT_BEND:-}
      CONCORD_DT: ${CONCORD_DT:-}
      CONCORD_DURATION: ${CONCORD_DURATION:-}
      CONCORD_INTEGRATOR: ${CONCORD_INTEGRATOR:-}
      CONCORD_RATE: ${CONCORD_RATE:-}
      CONCORD_TIME_SCALE: ${CONCORD_TIME_SCALE:-}
      CONCORD_CMD_TIMEOUT: ${CONCORD_CMD_TIMEOUT:-}
      CONCORD_STALE: ${CONCORD_STALE:-}
      CONCORD_START_TIMEOUT: ${CONCORD_START_TIMEOUT:-}
      CONCORD_CLAIM_HOLD: ${CONCORD_CLAIM_HOLD:-}
      CONCORD_RT_PRIORITY: ${CONCORD_RT_PRIORITY:-}
      CONCORD_PLANT: ${CONCORD_PLANT:-}  # pcc: a PCC robot's plant (the agents follow it)
      CONCORD_REALISE: ${CONCORD_REALISE:-}  # on a PCC plant, how every agent realises the law (they follow it)
      CONCORD_REPAIR: ${CONCORD_REPAIR:-}  # bridge: a dead segment's neighbours sum over each other
      CONCORD_ROBOT_FILE: ${CONCORD_ROBOT_FILE:-}  # a robot description inside the container, e.g. under /runs
      CONCORD_RUN: &run ${CONCORD_RUN:-compose}
      CONCORD_RESULT: /runs/${CONCORD_RUN:-compose}/plant_result.json
    # CONCORD_RT_PRIORITY (1-99) puts the plant's threads on SCHED_FIFO, which the container may do only with
    # this capability: uncomment it with the variable.
    # cap_add: [SYS_NICE]
    volumes:
      - ${CONCORD_RUNS:-./runs}:/runs
    depends_on: *after-router

  leader:
    image: *image
    command: python -m tip_leader
    environment:
      <<: *bus
      CONCORD_GAIN: ${CONCORD_GAIN:-}
      CONCORD_GAMMA: ${CONCORD_GAMMA:-}
      CONCORD_TARGET: ${CONCORD_TARGET:-}
      CONCORD_TRAJECTORY: ${CONCORD_TRAJECTORY:-}
      CONCORD_ROBOT_LENGTH: ${CONCORD_ROBOT_LENGTH:-}
      CONCORD_SEGMENTS: ${CONCORD_SEGMENTS:-}  # the size of a built-in trajectory: segments x segment length
      CONCORD_SEGMENT_LENGTH: ${CONCORD_SEGMENT_LENGTH:-}
      CONCORD_SPACING: ${CONCORD_SPACING:-}
    depends_on: *after-router

  segment:
    image: *image
    # Scale with --scale segment=N (N = CONCORD_SEGMENTS).  Each replica claims a
    # free slot 1..N from the plant; a replacement reclaims a freed one.
    command: python -m segment_agent
    environment:
      <<: *bus
      SEGMENT_INDEX: auto
      CONCORD_CLAIM_TIMEOUT: ${CONCORD_CLAIM_TIMEOUT:-0}
      CONCORD_SHAPE: ${CONCORD_SHAPE:-}
      CONCORD_SHAPE_GAIN: ${CONCORD_SHAPE_GAIN:-}
      CONCORD_BASE: ${CONCORD_BASE:-}
      CONCORD_PLANT: ${CONCORD_PLANT:-}
      CONCORD_REALISE: ${CONCORD_REALISE:-}
    depends_on: *after-router

  recorder:
    image: *image
    # Every bus message into /runs/<run>/run.mcap; with CONCORD_RERUN set, also
    # live to that Rerun server.
    command:
      - sh
      - -c
      - mkdir -p "/runs/$${CONCORD_RUN}" &&
        exec python -m recorder --out "/runs/$${CONCORD_RUN}/run.mcap" $${CONCORD_RERUN:+--rerun "$$CONCORD_RERUN"}
    environment:
      <<: *bus
      CONCORD_RUN: *run
      CONCORD_RERUN: ${CONCORD_RERUN:-}
    volumes:
      - ${CONCORD_RUNS:-./runs}:/runs
    depends_on: *after-router

  viewer:
    image: *image
    profiles: ["viewer"]
    # The Rerun web viewer: open http://localhost:9090/?url=rerun%2Bhttp://localhost:9876/proxy
    command:
      - sh
      - -c
      - exec "$$(python -c 'import os, rerun_cli; print(os.path.dirname(rerun_cli.__file__))')/rerun"
        --serve-web --bind 0.0.0.0 --port 9876 --web-viewer-port 9090
    stop_signal: SIGINT
    init: true  # the viewer as PID 1 would ignore SIGINT, and docker-compose down would kill it after 10 s
    ports:
      - "${CONCORD_VIEWER_BIND:-127.0.0.1}:${CONCORD_VIEWER_PORT:-9090}:9090"
      - "${CONCORD_VIEWER_BIND:-127.0.0.1}:${CONCORD_VIEWER_GRPC_PORT:-9876}:9876"
