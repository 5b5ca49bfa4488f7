# The flysend image: every agent process of docker-compose.yml runs in it.
# Build context: the repository root (docker compose does this; by hand:
#   docker build -f docker/Dockerfile -t flysend:0.1.0 .)
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
COPY pyproject.toml README.md ./
COPY protocol ./protocol
COPY services ./services
COPY sim_vehicles ./sim_vehicles
RUN pip install . && rm -rf build *.egg-info

# configs/ is mounted read-only and out/ is a volume (see docker-compose.yml).
CMD ["flysend", "--help"]
