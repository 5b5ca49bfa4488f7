# The flysend image: every agent process of docker-compose.yml runs in it.
# Build context: the repository root (docker compose does this, with the build args of
# docker-compose.yml). By hand:
#   docker build -f docker/Dockerfile \
#     --build-arg ZENOH_VERSION=$(python -c 'from protocol.zenoh_config import ZENOH_VERSION; print(ZENOH_VERSION)') \
#     --build-arg FLYSEND_UID=$(id -u) --build-arg FLYSEND_GID=$(id -g) -t flysend:0.1.0 .
# ZENOH_VERSION has no default on purpose: it is protocol.zenoh_config.ZENOH_VERSION, the
# version of the compose router image too (tests/test_compose.py checks that they agree).

# ---- build: the project as `make install` builds it (pip on pyproject.toml + setup.py),
# with a compiler, so the compiled seeker A* (services/core/_astar.c) is built here.
FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml setup.py README.md ./
COPY protocol ./protocol
COPY services ./services
COPY sim_vehicles ./sim_vehicles
RUN pip wheel --no-deps --wheel-dir /wheels .

# ---- runtime: no compiler, the wheel and its dependencies, a non-root user.
FROM python:3.11-slim
ARG ZENOH_VERSION
ARG FLYSEND_UID=1000
ARG FLYSEND_GID=1000
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
COPY --from=build /wheels /wheels
RUN test -n "$ZENOH_VERSION" || { echo "build arg ZENOH_VERSION is required (see docker-compose.yml)"; exit 1; }
RUN pip install /wheels/*.whl "eclipse-zenoh==${ZENOH_VERSION}" && rm -rf /wheels
# Fails the build if the compiled A* is missing (setup.py would otherwise fall back to Python quietly).
RUN python -c "import services.core._astar"
# The user every container runs as: give it your uid/gid so the ./out volume fills with your files.
RUN groupadd --gid "$FLYSEND_GID" flysend \
    && useradd --uid "$FLYSEND_UID" --gid "$FLYSEND_GID" --no-create-home --home-dir /app --shell /usr/sbin/nologin flysend \
    && mkdir -p /app/out && chown "$FLYSEND_UID:$FLYSEND_GID" /app /app/out
USER flysend
WORKDIR /app

# configs/ is mounted read-only and out/ is a volume (see docker-compose.yml).
CMD ["flysend", "--help"]
