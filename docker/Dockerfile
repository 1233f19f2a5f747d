# syntax=docker/dockerfile:1
# The tubempc services image: one image, one service per container, chosen by the command
# (`tubempc design|controller|plant|recorder|router ...`, see deploy/docker-compose.yml).
#
# Build from the repository root (the build context must hold pyproject.toml):
#   docker build -f docker/Dockerfile -t tubempc .
# Run one service:
#   docker run --rm tubempc tubempc plant --help

ARG PYTHON_IMAGE=python:3.11-slim

# ---- build: compile the wheels that have no binary distribution --------------------------
FROM ${PYTHON_IMAGE} AS build
# pycddlib-standalone compiles cddlib's C sources (no wheel for every platform).
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md ./
COPY tubempc ./tubempc
COPY services ./services
RUN pip wheel --no-cache-dir --wheel-dir /wheels .

# ---- runtime: no compiler, no sources, a non-root user -----------------------------------
FROM ${PYTHON_IMAGE}
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels
COPY docker/healthcheck.py /usr/local/bin/tubempc-healthcheck
# /data/runs (recordings) and /data/design (artefact, design cache) are volume mount points;
# created here, owned by the service user, so that named volumes start writable.
RUN chmod 755 /usr/local/bin/tubempc-healthcheck \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin tubempc \
    && mkdir -p /data/runs /data/design \
    && chown -R tubempc:tubempc /data
USER tubempc
WORKDIR /data
# The design cache (tubempc.robot.design.default_cache_dir) when --cache-dir is not given.
ENV TUBEMPC_CACHE=/data/design/cache
EXPOSE 7447/tcp
CMD ["tubempc", "--help"]
