# The tubempc services image: one image, one service per container, chosen by the command
# (`tubempc design|controller|plant|recorder|router ...`, see deploy/docker-compose.yml).
# Plain Dockerfile syntax (no `# syntax=` line: BuildKit would fetch that frontend image from
# Docker Hub), built the same by BuildKit and by the classic builder of Docker Engine 20.10.
#
# Build from the repository root (the build context must hold pyproject.toml):
#   docker build -f docker/Dockerfile -t tubempc .
# Run one service:
#   docker run --rm tubempc tubempc plant --help
#
# Build arguments:
#   PYTHON_IMAGE        the base image (default python:3.11-slim): any Debian-based image with
#                       python3 and its venv module, e.g. the one docker/build-base-image
#                       makes without Docker Hub
#   TUBEMPC_WHEELHOUSE  empty (default): the dependencies come from the package index (PyPI),
#                       pycddlib-standalone is compiled with build-essential from apt.
#                       1: they come from docker/wheelhouse/ alone (docker/build-wheelhouse
#                       fills it on the host): no package index, no apt, no network.

ARG PYTHON_IMAGE=python:3.11-slim

# ---- build: the wheels of tubempc and of everything it needs -----------------------------
FROM ${PYTHON_IMAGE} AS build
ARG TUBEMPC_WHEELHOUSE=
# pycddlib-standalone compiles cddlib's C sources (no wheel for every platform): a compiler,
# and the Python headers where the base image has none (Debian's python3 without -dev).
RUN if [ -z "$TUBEMPC_WHEELHOUSE" ]; then \
      pkgs=build-essential; \
      python3 -c 'import os, sysconfig; assert os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h"))' \
        2>/dev/null || pkgs="$pkgs python3-dev"; \
      apt-get update \
      && apt-get install -y --no-install-recommends $pkgs \
      && rm -rf /var/lib/apt/lists/*; \
    fi
WORKDIR /src
COPY docker/wheelhouse ./wheelhouse
COPY pyproject.toml README.md ./
COPY tubempc ./tubempc
COPY services ./services
RUN if [ -n "$TUBEMPC_WHEELHOUSE" ]; then set -- --no-index --find-links /src/wheelhouse; fi \
    && python3 -m venv /opt/build \
    && /opt/build/bin/pip wheel --no-cache-dir --disable-pip-version-check "$@" \
         --wheel-dir /wheels .

# ---- runtime: no compiler, no sources, a non-root user -----------------------------------
FROM ${PYTHON_IMAGE}
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/tubempc/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
COPY --from=build /wheels /wheels
# A virtual environment: works the same on python:3.11-slim and on a Debian python3 whose
# system site-packages are externally managed (PEP 668). /wheels holds every dependency.
RUN python3 -m venv /opt/tubempc \
    && /opt/tubempc/bin/pip install --no-cache-dir --no-index /wheels/*.whl \
    && rm -rf /wheels
COPY docker/healthcheck.py /usr/local/bin/tubempc-healthcheck
# /data/runs (recordings) and /data/design (artefact, design cache) are volume mount points,
# and /data/state, a service's own state in the per-host compose files (`tubempc hosts`);
# created here, owned by the service user, so that named volumes start writable.
RUN chmod 755 /usr/local/bin/tubempc-healthcheck \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin tubempc \
    && mkdir -p /data/runs /data/design /data/state \
    && chown -R tubempc:tubempc /data
USER tubempc
WORKDIR /data
# The design cache (tubempc.robot.design.default_cache_dir) when --cache-dir is not given.
ENV TUBEMPC_CACHE=/data/design/cache
EXPOSE 7447/tcp
CMD ["tubempc", "--help"]
