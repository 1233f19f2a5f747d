# Override: the Zenoh router from the project's own image (`tubempc router`: Zenoh's router
# embedded in the Python package eclipse-zenoh, the same wire protocol and router.json5) in
# place of the official eclipse/zenoh image, for a machine that cannot pull from Docker Hub:
#
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.tubempc-router.yml \
#     up --build --abort-on-container-exit --exit-code-from plant
#
# Everything else (ports, router.json5, restart policy) is deploy/docker-compose.yml's.
# docs/deployment.md explains it.

services:
  router:
    image: "${TUBEMPC_IMAGE:-tubempc:latest}"
    build:
      context: ".."
      dockerfile: "docker/Dockerfile"
      args:
        PYTHON_IMAGE: "${TUBEMPC_PYTHON_IMAGE:-python:3.11-slim}"
        TUBEMPC_WHEELHOUSE: "${TUBEMPC_WHEELHOUSE:-}"
    command: ["tubempc", "router", "--config", "/etc/zenoh/router.json5"]
    healthcheck:
      # The image has no nc: the router's own liveliness token, tubempc/alive/router.
      test: ["CMD", "tubempc-healthcheck", "router", "--connect", "tcp/127.0.0.1:7447"]
