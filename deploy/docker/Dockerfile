# syntax=docker/dockerfile:1
#
# One image for every marl process (router, learner, worker, monitor, eval).
# Build from the repository root:
#   docker build -f deploy/docker/Dockerfile -t marl-zenoh:latest .
# Run:
#   docker run --rm marl-zenoh:latest --help
#   docker run --rm -p 7447:7447 \
#       -v "$PWD/deploy/secrets/credentials.txt:/app/deploy/zenoh/credentials.txt:ro" \
#       marl-zenoh:latest router --config deploy/zenoh/router-auth.json5 --listen tcp/0.0.0.0:7447
#
# The working directory is /app, a copy of the repository, so the relative paths used in
# the docs (configs/..., deploy/zenoh/...) work inside the container as they do in a
# checkout. Secrets (deploy/secrets/ from deploy/make-secrets.sh, deploy/zenoh/credentials.txt)
# and certificates (deploy/zenoh/certs/) are never baked in (see Dockerfile.dockerignore):
# mount them, as deploy/docker/compose.yaml and deploy/k8s do.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# torch first, from the CPU-only index (the default index would pull a CUDA build of
# several GB). Its own layer, so code changes do not reinstall it.
RUN pip install --index-url https://download.pytorch.org/whl/cpu 'torch>=2.4,<2.14'

WORKDIR /app
COPY . /app
RUN pip install . \
    && useradd --create-home --uid 1000 --user-group marl \
    && mkdir -p /app/runs \
    && chown marl:marl /app/runs

USER marl
# Checkpoints and metrics of `marl learner` go to runs/<run> by default: mount a volume on
# /app/runs for the learner (no VOLUME line, so workers do not leave anonymous volumes).
# 7447: Zenoh over TCP (router.json5, router-auth.json5); 7448: Zenoh over TLS (router-tls.json5).
EXPOSE 7447 7448

ENTRYPOINT ["marl"]
CMD ["--help"]
