# syntax=docker/dockerfile:1
# pop serve: HTTP (POP_PORT 8000) and gRPC (POP_GRPC_PORT 50051) in one process, CPU torch,
# the shipped checkpoints inside (package data of pop/model/checkpoints).
#   docker build -f deploy/Dockerfile -t pop-prediction-service .     (from the repository root)
# Checked offline by tests/deploy/test_deploy.py (a rule check, not hadolint); dockerfilelint 1.8.0
# flags only HEALTHCHECK --start-period, a false positive of its option regex (--\w+).
# Build arguments (defaults for the real world; bench/image_check.py sets all of them to build
# and run the image where no registry and no PyTorch index can be reached):
#   BASE_IMAGE       both stages' base: Python 3.11 with venv, groupadd and useradd
#   TORCH_INDEX_URL  where torch==2.13.0 (CPU) and its dependencies come from
#   PIP_INDEX_URL    where everything else comes from; PIP_CERT, a CA bundle for it (a path in
#                    the build, e.g. a mounted file). pip reads both from the environment, and
#                    build arguments stay in the image's history: no credentials in them
ARG BASE_IMAGE=python:3.11-slim-bookworm

# -- build: a virtual environment with CPU torch and the package --------------------------
FROM ${BASE_IMAGE} AS build
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG PIP_INDEX_URL=https://pypi.org/simple
ARG PIP_CERT=
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# the CPU build first, from PyTorch's CPU index: PyPI's torch==2.13.0 would pull CUDA
RUN pip install --index-url "${TORCH_INDEX_URL}" torch==2.13.0
WORKDIR /src
# every runtime dependency at its locked version (make lock), torch already satisfied above
COPY requirements.lock ./
RUN pip install -r requirements.lock
# the two distributions of the namespace pop: the client (SDK, stubs) and the server, which
# carries the shipped checkpoints as package data of pop/model/checkpoints
COPY pyproject.toml README.md LICENSE NOTICE ./
COPY clients/ clients/
COPY pop/ pop/
RUN pip install --no-deps ./clients . \
    && pip check \
    && python -c "from pop.model.checkpoint import shipped_checkpoint as c; \
assert all(c(n).is_file() for n in ('hivt', 'pop')), 'shipped checkpoints missing'"

# -- runtime: the environment only, as a non-root user ------------------------------------
FROM ${BASE_IMAGE} AS runtime
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    POP_HOST=0.0.0.0 \
    POP_PORT=8000 \
    POP_GRPC_PORT=50051 \
    POP_PROBE_PORT=8081 \
    POP_TORCH_THREADS=1
RUN groupadd --system --gid 10001 pop \
    && useradd --system --uid 10001 --gid pop --home-dir /home/pop --create-home pop
COPY --from=build /opt/venv /opt/venv
USER 10001:10001
WORKDIR /home/pop
EXPOSE 8000 50051
# ready = both models loaded (503 while loading); the start period covers the model load.
# On the probe port (POP_PROBE_PORT): plain HTTP with /livez and /readyz only, whatever the
# TLS settings, so the check needs no certificate (8081 is not exposed: probes only)
HEALTHCHECK --interval=15s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('POP_PROBE_PORT', '8081'), timeout=2)"]
# SIGTERM drains gRPC then HTTP within 10 s (pop/service/process.py GRACE_S)
STOPSIGNAL SIGTERM
ENTRYPOINT ["pop"]
CMD ["serve"]
