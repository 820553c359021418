# syntax=docker/dockerfile:1.7
# speechmesh on CPU: the REST (8000) and gRPC (50051) service with the default model and its ONNX graph built in.
#   docker build -t speechmesh .
#   docker run --rm -p 8000:8000 -p 50051:50051 speechmesh
# Configuration only through SPEECHMESH_* environment variables (service/speechmesh/server/settings.py).
# Sizes and how they were measured: docs/deployment.md.

ARG PYTHON_IMAGE=python:3.11.11-slim-bookworm
ARG NODE_IMAGE=node:22.12.0-bookworm-slim

# --- 1. the web demo (clients/web), when the repository has one -------------------------------------------------
FROM ${NODE_IMAGE} AS web
WORKDIR /src
# The bind mount reads clients/web from the build context without a COPY that fails when it is absent.
RUN --mount=type=bind,target=/ctx \
    mkdir -p /src/service/speechmesh/server/web \
    && if [ -f /ctx/clients/web/package.json ]; then \
         mkdir -p /src/clients && cp -r /ctx/clients/web /src/clients/web \
         && npm ci --prefix /src/clients/web --no-audit --no-fund \
         && npm run --prefix /src/clients/web build; \
       fi

# --- 2. the Python environment: the runtime lock (no torch), the package, the text model's graph ----------------
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PATH=/opt/venv/bin:$PATH SPEECHMESH_CACHE=/opt/speechmesh
RUN python -m venv /opt/venv
WORKDIR /src
# Exactly the serving set (deploy/runtime_requirements.py generates it from pyproject and requirements.lock):
# ONNX Runtime runs both networks, so neither torch nor transformers is installed.
COPY requirements-runtime.lock deploy/runtime_requirements.py ./
RUN pip install --no-deps -r requirements-runtime.lock
COPY pyproject.toml README.md ./
COPY service ./service
RUN pip install --no-deps . \
    && python runtime_requirements.py --check
COPY --from=web /src/service/speechmesh/server/web /opt/venv/lib/python3.11/site-packages/speechmesh/server/web
COPY proto ./proto
# Built in, so no replica does it at startup: the gRPC stubs and Audio2Face-3D's descriptors (speechmesh/_gen, from
# proto/) and the text model's ONNX graph (into /opt/speechmesh, read-only at run time as SPEECHMESH_PREBUILT, so a
# fresh cache volume does not hide it); the fusion model's graph ships
# in the package beside its weights. Then a smoke import.
RUN SPEECHMESH_PROTO_DIR=/src/proto python -m speechmesh.server.proto \
    && SPEECHMESH_PROTO_DIR=/src/proto python -m speechmesh.server.a2f_proto \
    && python -m speechmesh.text_onnx \
    && python -c "import speechmesh.server.app, speechmesh.server.grpc_server"

# --- 3. the runtime: the venv, libgomp (ctranslate2, ONNX Runtime), a non-root user ------------------------------
FROM ${PYTHON_IMAGE} AS runtime
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*
RUN groupadd --system --gid 10001 speechmesh \
    && useradd --system --uid 10001 --gid speechmesh --create-home --home-dir /home/speechmesh \
         --shell /usr/sbin/nologin speechmesh \
    && install -d -o speechmesh -g speechmesh /var/cache/speechmesh
COPY --from=build /opt/venv /opt/venv
COPY --from=build /opt/speechmesh /opt/speechmesh
# SPEECHMESH_HOST: listen on every interface (the default, 127.0.0.1, is unreachable from outside a container).
# SPEECHMESH_CACHE, XDG_CACHE_HOME, HF_HOME: the one writable place; SPEECHMESH_PREBUILT: the text model's graph.
# *_OFFLINE: nothing is ever fetched from a model hub at run time; the text model ships inside its wheel.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    SPEECHMESH_HOST=0.0.0.0 \
    SPEECHMESH_PORT=8000 \
    SPEECHMESH_GRPC_PORT=50051 \
    SPEECHMESH_CACHE=/var/cache/speechmesh \
    SPEECHMESH_PREBUILT=/opt/speechmesh \
    XDG_CACHE_HOME=/var/cache/speechmesh \
    HF_HOME=/var/cache/speechmesh/huggingface \
    HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1
USER 10001:10001
WORKDIR /home/speechmesh
EXPOSE 8000 50051
# Liveness only (the process answers); readiness (/readyz: model loaded, pool up) is the orchestrator's probe.
HEALTHCHECK --interval=15s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('SPEECHMESH_PORT', '8000'), timeout=4)"]
ENTRYPOINT ["speechmesh"]
CMD ["serve"]
