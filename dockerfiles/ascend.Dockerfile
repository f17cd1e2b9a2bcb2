# syntax=docker/dockerfile:1
# lapla on Ascend NPUs (910B): a CANN base with Python 3.11, torch 2.13.0 (CPU build, as torch_npu
# requires) + torch_npu 2.13.0, DeepSpeed installed with DS_ACCELERATOR=npu (HCCL; NPU ops are
# built by CANN at run time). The CANN version must be the one torch_npu's release names.
#   docker build -f dockerfiles/ascend.Dockerfile -t lapla:ascend .
#   docker run --rm --device /dev/davinci0 --device /dev/davinci_manager --device /dev/devmm_svm \
#     --device /dev/hisi_hdc -v /usr/local/Ascend/driver:/usr/local/Ascend/driver:ro \
#     -v "$PWD":/opt/lapla lapla:ascend dvc repro finetune
# Versions come from requirements.lock (the ARGs below must equal it: tests/test_dockerfiles.py).
ARG CANN_VERSION=9.1.0
ARG CANN_IMAGE=ascendai/cann:${CANN_VERSION}-910b-ubuntu22.04-py3.11

FROM ${CANN_IMAGE} AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_NPU_VERSION=2.13.0
ARG DEEPSPEED_VERSION=0.19.8
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 VIRTUAL_ENV=/opt/venv
RUN python3.11 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /opt/lapla
COPY requirements.lock ./
# torch's CPU build (x86_64: 2.13.0+cpu from PyTorch's CPU index; aarch64: PyPI's), then torch_npu
RUN grep -v '^deepspeed==' requirements.lock > /tmp/requirements.txt \
    && pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu -r /tmp/requirements.txt \
    && pip install --no-cache-dir "torch-npu==${TORCH_NPU_VERSION}" \
    && python -c "import torch; assert torch.__version__.split('+')[0] == '${TORCH_VERSION}', torch.__version__"
RUN grep -qx "deepspeed==${DEEPSPEED_VERSION}" requirements.lock \
    && DS_ACCELERATOR=npu pip install --no-cache-dir --no-build-isolation --no-deps "deepspeed==${DEEPSPEED_VERSION}"
COPY . .
RUN pip install --no-cache-dir --no-deps -e . \
    && python -c "from lapla.serve.proto import egodriver_pb2, egodriver_pb2_grpc"

FROM ${CANN_IMAGE}
ARG LAPLA_VERSION=0.1.0
ARG CANN_VERSION=9.1.0
ARG TORCH_VERSION=2.13.0
ARG TORCH_NPU_VERSION=2.13.0
ARG DEEPSPEED_VERSION=0.19.8
LABEL org.opencontainers.image.title="lapla (ascend)" \
      org.opencontainers.image.description="LaPla pipeline and planner server, Ascend NPU (CANN)" \
      org.opencontainers.image.version="${LAPLA_VERSION}" \
      org.opencontainers.image.licenses="Apache-2.0" \
      io.lapla.cann.version="${CANN_VERSION}" \
      io.lapla.torch.version="${TORCH_VERSION}" \
      io.lapla.torch-npu.version="${TORCH_NPU_VERSION}" \
      io.lapla.deepspeed.version="${DEEPSPEED_VERSION}"
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 git \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 1000 --shell /bin/bash lapla \
    && (getent group HwHiAiUser >/dev/null && usermod -aG HwHiAiUser lapla || true)
COPY --from=build /opt/venv /opt/venv
COPY --from=build --chown=lapla:lapla /opt/lapla /opt/lapla
ENV VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH DS_ACCELERATOR=npu MLFLOW_DISABLE_TELEMETRY=true \
    LAPLA_SERVE_PORT=6789
WORKDIR /opt/lapla
USER 1000:1000
EXPOSE 6789
HEALTHCHECK --interval=30s --timeout=10s --start-period=120s --retries=3 \
    CMD ["python", "/opt/lapla/dockerfiles/healthcheck.py"]
# the CANN environment (set_env.sh) for every command, then the command
ENTRYPOINT ["/opt/lapla/dockerfiles/ascend-entrypoint.sh"]
CMD ["lapla", "serve", "--planner", "/models/planner", "--host", "0.0.0.0", "--port", "6789"]
