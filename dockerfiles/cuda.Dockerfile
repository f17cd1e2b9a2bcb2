# syntax=docker/dockerfile:1
# lapla on NVIDIA GPUs: CUDA runtime base, torch 2.13.0 (its CUDA 13.0 build from PyPI), DeepSpeed
# with its training ops (fused/CPU Adam, utils, async I/O) prebuilt by nvcc in the build stage.
#   docker build -f dockerfiles/cuda.Dockerfile -t lapla:cuda .
#   docker run --rm --gpus all --ipc=host -v "$PWD":/opt/lapla lapla:cuda dvc repro finetune
# Versions come from requirements.lock (the ARGs below must equal it: tests/test_dockerfiles.py).
ARG CUDA_VERSION=13.0.1
ARG UBUNTU_VERSION=24.04
ARG UV_VERSION=0.13.8

FROM ghcr.io/astral-sh/uv:${UV_VERSION} AS uv

FROM nvidia/cuda:${CUDA_VERSION}-devel-ubuntu${UBUNTU_VERSION} AS build
ARG PYTHON_VERSION=3.11
ARG TORCH_VERSION=2.13.0
ARG DEEPSPEED_VERSION=0.19.8
# A100, L40S/RTX, H100/H200, B200
ARG TORCH_CUDA_ARCH_LIST="8.0;8.9;9.0;10.0"
COPY --from=uv /uv /usr/local/bin/uv
# libaio for DeepSpeed's async I/O op (NVMe offload)
RUN apt-get update \
    && apt-get install -y --no-install-recommends libaio-dev git \
    && rm -rf /var/lib/apt/lists/*
ENV UV_PYTHON_INSTALL_DIR=/opt/python UV_NO_CACHE=1 VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH
RUN uv python install "${PYTHON_VERSION}" && uv venv --python "${PYTHON_VERSION}" /opt/venv
WORKDIR /opt/lapla
COPY requirements.lock ./
# everything but DeepSpeed from the lock (torch==2.13.0 from PyPI is the CUDA 13.0 build) ...
RUN grep -v '^deepspeed==' requirements.lock > /tmp/requirements.txt \
    && uv pip install --python /opt/venv/bin/python -r /tmp/requirements.txt \
    && python -c "import torch; assert torch.__version__ == '${TORCH_VERSION}', torch.__version__; print(torch.version.cuda)"
# ... then DeepSpeed at the lock's version, its ops compiled against this torch and CUDA
RUN grep -qx "deepspeed==${DEEPSPEED_VERSION}" requirements.lock \
    && DS_ACCELERATOR=cuda DS_BUILD_FUSED_ADAM=1 DS_BUILD_CPU_ADAM=1 DS_BUILD_UTILS=1 DS_BUILD_AIO=1 \
       TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST}" MAX_JOBS=8 \
       uv pip install --python /opt/venv/bin/python --no-build-isolation --no-deps "deepspeed==${DEEPSPEED_VERSION}" \
    && DS_ACCELERATOR=cuda python -m deepspeed.env_report
COPY . .
# --compile-bytecode: uv compiles the whole venv (it writes no bytecode by default, and a container's
# __pycache__ files are lost with it, so every launch would compile torch and Lightning again)
RUN uv pip install --python /opt/venv/bin/python --no-deps --compile-bytecode -e . \
    && python -c "from lapla.serve.proto import egodriver_pb2, egodriver_pb2_grpc"

FROM nvidia/cuda:${CUDA_VERSION}-runtime-ubuntu${UBUNTU_VERSION}
ARG LAPLA_VERSION=0.1.0
ARG CUDA_VERSION=13.0.1
ARG TORCH_VERSION=2.13.0
ARG DEEPSPEED_VERSION=0.19.8
LABEL org.opencontainers.image.title="lapla (cuda)" \
      org.opencontainers.image.description="LaPla pipeline and planner server, NVIDIA CUDA" \
      org.opencontainers.image.version="${LAPLA_VERSION}" \
      org.opencontainers.image.licenses="Apache-2.0" \
      io.lapla.cuda.version="${CUDA_VERSION}" \
      io.lapla.torch.version="${TORCH_VERSION}" \
      io.lapla.deepspeed.version="${DEEPSPEED_VERSION}"
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 libaio1t64 git \
    && rm -rf /var/lib/apt/lists/* \
    && (userdel --remove ubuntu 2>/dev/null || true) \
    && useradd --create-home --uid 1000 --shell /bin/bash lapla
COPY --from=build /opt/python /opt/python
COPY --from=build /opt/venv /opt/venv
COPY --from=build --chown=lapla:lapla /opt/lapla /opt/lapla
ENV VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH DS_ACCELERATOR=cuda MLFLOW_DISABLE_TELEMETRY=true \
    LAPLA_SERVE_PORT=6789
WORKDIR /opt/lapla
USER 1000:1000
EXPOSE 6789
HEALTHCHECK --interval=30s --timeout=10s --start-period=120s --retries=3 \
    CMD ["python", "/opt/lapla/dockerfiles/healthcheck.py"]
CMD ["lapla", "serve", "--planner", "/models/planner", "--host", "0.0.0.0", "--port", "6789"]
