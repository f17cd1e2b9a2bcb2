# syntax=docker/dockerfile:1
# lapla on CPU: the pipeline (DVC stages) and the `lapla serve` planner server.
#   docker build -f dockerfiles/cpu.Dockerfile -t lapla:cpu .
#   docker run --rm -p 6789:6789 -v "$PWD/models/planner:/models/planner:ro" lapla:cpu
# Versions come from requirements.lock (the ARGs below must equal it: tests/test_dockerfiles.py).
ARG PYTHON_VERSION=3.11
ARG DEBIAN_RELEASE=bookworm

FROM python:${PYTHON_VERSION}-slim-${DEBIAN_RELEASE} AS build
ARG TORCH_VERSION=2.13.0
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH
RUN python -m venv /opt/venv
WORKDIR /opt/lapla
COPY requirements.lock ./
# torch==2.13.0 in the lock resolves to the CPU build (2.13.0+cpu) from PyTorch's CPU index
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu -r requirements.lock \
    && python -c "import torch; assert torch.__version__.split('+')[0] == '${TORCH_VERSION}', torch.__version__"
COPY . .
# editable: a checkout mounted over /opt/lapla runs its own code; the gRPC stubs are generated now
RUN pip install --no-cache-dir --no-deps -e . \
    && python -c "from lapla.serve.proto import egodriver_pb2, egodriver_pb2_grpc"

FROM python:${PYTHON_VERSION}-slim-${DEBIAN_RELEASE}
ARG LAPLA_VERSION=0.1.0
ARG TORCH_VERSION=2.13.0
ARG DEEPSPEED_VERSION=0.19.8
LABEL org.opencontainers.image.title="lapla (cpu)" \
      org.opencontainers.image.description="LaPla pipeline and planner server, CPU" \
      org.opencontainers.image.version="${LAPLA_VERSION}" \
      org.opencontainers.image.licenses="Apache-2.0" \
      io.lapla.torch.version="${TORCH_VERSION}+cpu" \
      io.lapla.deepspeed.version="${DEEPSPEED_VERSION}"
# OpenCV's GL and GLib libraries (the Makefile's DEBIAN_PACKAGES); git for DVC
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 git \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 1000 --shell /bin/bash lapla
COPY --from=build /opt/venv /opt/venv
COPY --from=build --chown=lapla:lapla /opt/lapla /opt/lapla
ENV VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH OMP_NUM_THREADS=1 DS_ACCELERATOR=cpu \
    MLFLOW_DISABLE_TELEMETRY=true LAPLA_SERVE_PORT=6789
WORKDIR /opt/lapla
USER 1000:1000
EXPOSE 6789
HEALTHCHECK --interval=30s --timeout=10s --start-period=60s --retries=3 \
    CMD ["python", "/opt/lapla/dockerfiles/healthcheck.py"]
CMD ["lapla", "serve", "--planner", "/models/planner", "--host", "0.0.0.0", "--port", "6789"]
