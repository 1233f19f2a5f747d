# The distributed tubempc demo as a docker-compose deployment: a Zenoh router from the
# official eclipse/zenoh image, and the design, recorder, controller and plant services,
# each its own container from the image of docker/Dockerfile, all connected to the router
# by explicit endpoints (UDP multicast scouting does not cross the bridge network).
#
#   docker compose -f deploy/docker-compose.yml up --build --abort-on-container-exit --exit-code-from plant
#
# Needs Docker Engine 20.10 or later and Docker Compose v2 (`docker compose`; the Python
# docker-compose 1.x is not supported). Nothing here needs a newer engine: no
# healthcheck.start_interval (Engine 25), so the healthchecks probe every 5 s from the start.
#
# The plant runs the scenario to its end and exits; --abort-on-container-exit then stops the
# others (SIGTERM: the recorder finishes its MCAP file). The recording and the design
# artefact stay in the named volumes `recordings` and `design`:
#   docker compose -f deploy/docker-compose.yml cp recorder:/data/runs/run.mcap runs/compose/
#
# Without Docker Hub: build a base image (docker/build-base-image), the wheels
# (docker/build-wheelhouse) and add the override deploy/docker-compose.tubempc-router.yml
# (the router from the project's own image); docs/deployment.md has the recipe.
#
# Environment overrides (shell or deploy/.env), each with its default:
#   TUBEMPC_SCENARIO     challenging  scenario name (challenging, agriculture, smoke) or a
#                                     TOML path inside the containers; the same for the
#                                     design, the controller and the plant
#   TUBEMPC_ROBOTS       1            robots simulated by the plant (r0..r{M-1})
#   TUBEMPC_CLOCK        lockstep     plant clock: lockstep or realtime
#   TUBEMPC_SPEED        1.0          realtime clock speed-up factor
#   TUBEMPC_CONTROLLER   online       online, offline or lf
#   TUBEMPC_ROUTER_BIND  127.0.0.1    host address the router's port is published on
#   TUBEMPC_ROUTER_PORT  7447         host port of the router (outside clients, tubempc CLI)
#   RUST_LOG             info         zenohd log level
#   TUBEMPC_IMAGE        tubempc:latest   tag of the services image (built here)
#   TUBEMPC_PYTHON_IMAGE python:3.11-slim base image of the build (PYTHON_IMAGE build argument)
#   TUBEMPC_WHEELHOUSE   (empty)      1: install from docker/wheelhouse/ only, no package index
# docs/deployment.md explains all of it, and how to run the same as local processes.

name: tubempc

services:
  router:
    # The Zenoh router, pinned to the minor version of the Python package (eclipse-zenoh
    # 1.10): the wire protocol is compatible across 1.x, the configuration keys and the
    # access-control message names are the ones checked with 1.10.
    image: "eclipse/zenoh:1.10.2"
    init: true
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - "./zenoh/router.json5:/etc/zenoh/router.json5:ro"
    ports:
      - "${TUBEMPC_ROUTER_BIND:-127.0.0.1}:${TUBEMPC_ROUTER_PORT:-7447}:7447/tcp"
    environment:
      RUST_LOG: "${RUST_LOG:-info}"
    healthcheck:
      # Informational (docker compose ps): the services do not wait for it, they retry
      # their connection until the router answers (connect/timeout_ms -1 in client.json5).
      test: ["CMD-SHELL", "nc -z 127.0.0.1 7447 || exit 1"]
      interval: 10s
      timeout: 5s
      retries: 3
    restart: unless-stopped

  design:
    image: "${TUBEMPC_IMAGE:-tubempc:latest}"
    build:
      context: ".."
      dockerfile: "docker/Dockerfile"
      args:
        PYTHON_IMAGE: "${TUBEMPC_PYTHON_IMAGE:-python:3.11-slim}"
        TUBEMPC_WHEELHOUSE: "${TUBEMPC_WHEELHOUSE:-}"
    init: true
    command: ["tubempc", "design", "--connect", "tcp/router:7447", "--config", "/etc/tubempc/zenoh/client.json5", "--scenario", "${TUBEMPC_SCENARIO:-challenging}", "--out", "/data/design/design.json", "--cache-dir", "/data/design/cache"]
    volumes:
      - "./zenoh/client.json5:/etc/tubempc/zenoh/client.json5:ro"
      - "design:/data/design"
    depends_on:
      router:
        condition: service_started
    healthcheck:
      # Healthy once the token tubempc/alive/designer is on the bus: the artefact is
      # computed (or loaded from the cache volume) and served; and while its loop beats
      # (tubempc/beat/designer: a stuck loop is unhealthy, though its token lives on).
      test: ["CMD", "tubempc-healthcheck", "designer", "--connect", "tcp/router:7447", "--config", "/etc/tubempc/zenoh/client.json5", "--beat-within", "2"]
      interval: 5s
      timeout: 10s
      retries: 3
      start_period: 600s
    restart: on-failure

  recorder:
    image: "${TUBEMPC_IMAGE:-tubempc:latest}"
    build:
      context: ".."
      dockerfile: "docker/Dockerfile"
      args:
        PYTHON_IMAGE: "${TUBEMPC_PYTHON_IMAGE:-python:3.11-slim}"
        TUBEMPC_WHEELHOUSE: "${TUBEMPC_WHEELHOUSE:-}"
    init: true
    command: ["tubempc", "recorder", "--connect", "tcp/router:7447", "--config", "/etc/tubempc/zenoh/client.json5", "--out", "/data/runs/run.mcap", "--flush-interval", "0.5"]
    volumes:
      - "./zenoh/client.json5:/etc/tubempc/zenoh/client.json5:ro"
      - "recordings:/data/runs"
    depends_on:
      router:
        condition: service_started
    healthcheck:
      test: ["CMD", "tubempc-healthcheck", "recorder", "--connect", "tcp/router:7447", "--config", "/etc/tubempc/zenoh/client.json5", "--beat-within", "2"]
      interval: 5s
      timeout: 10s
      retries: 3
      start_period: 60s
    # SIGTERM drains the queue and finishes the MCAP file: give it time before SIGKILL.
    stop_grace_period: 30s
    restart: on-failure

  controller:
    image: "${TUBEMPC_IMAGE:-tubempc:latest}"
    build:
      context: ".."
      dockerfile: "docker/Dockerfile"
      args:
        PYTHON_IMAGE: "${TUBEMPC_PYTHON_IMAGE:-python:3.11-slim}"
        TUBEMPC_WHEELHOUSE: "${TUBEMPC_WHEELHOUSE:-}"
    init: true
    command: ["tubempc", "controller", "--connect", "tcp/router:7447", "--config", "/etc/tubempc/zenoh/client.json5", "--scenario", "${TUBEMPC_SCENARIO:-challenging}", "--controller", "${TUBEMPC_CONTROLLER:-online}", "--artefact", "/data/design/controller-artefact.json", "--design-timeout", "600"]
    volumes:
      - "./zenoh/client.json5:/etc/tubempc/zenoh/client.json5:ro"
      - "design:/data/design"
    depends_on:
      router:
        condition: service_started
      design:
        condition: service_healthy
    healthcheck:
      # Healthy once tubempc/alive/controller is declared: the artefact is fetched (its
      # hash checked) and the state subscriber is in place; and while its loop beats.
      test: ["CMD", "tubempc-healthcheck", "controller", "--connect", "tcp/router:7447", "--config", "/etc/tubempc/zenoh/client.json5", "--beat-within", "2"]
      interval: 5s
      timeout: 10s
      retries: 3
      start_period: 120s
    restart: on-failure

  plant:
    image: "${TUBEMPC_IMAGE:-tubempc:latest}"
    build:
      context: ".."
      dockerfile: "docker/Dockerfile"
      args:
        PYTHON_IMAGE: "${TUBEMPC_PYTHON_IMAGE:-python:3.11-slim}"
        TUBEMPC_WHEELHOUSE: "${TUBEMPC_WHEELHOUSE:-}"
    init: true
    command: ["tubempc", "plant", "--connect", "tcp/router:7447", "--config", "/etc/tubempc/zenoh/client.json5", "--scenario", "${TUBEMPC_SCENARIO:-challenging}", "--robots", "${TUBEMPC_ROBOTS:-1}", "--clock", "${TUBEMPC_CLOCK:-lockstep}", "--speed", "${TUBEMPC_SPEED:-1.0}", "--require", "controller,recorder,designer", "--wait-peers", "600"]
    volumes:
      - "./zenoh/client.json5:/etc/tubempc/zenoh/client.json5:ro"
    depends_on:
      router:
        condition: service_started
      recorder:
        condition: service_healthy
      controller:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "tubempc-healthcheck", "plant", "--connect", "tcp/router:7447", "--config", "/etc/tubempc/zenoh/client.json5"]
      interval: 5s
      timeout: 10s
      retries: 3
      start_period: 30s
    # The plant runs the scenario once: its exit ends the demo.
    restart: "no"

volumes:
  recordings: {}
  design: {}
