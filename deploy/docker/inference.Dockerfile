# syntax=docker/dockerfile:1.7
# The inference service: the policies on CPU torch. Build from the repository root:
#   docker build -f deploy/docker/inference.Dockerfile -t rewind/inference .
# For a GPU image, change TORCH_INDEX to a CUDA wheel index (and the base image to one with CUDA).
ARG PYTHON_IMAGE=python:3.11.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS builder
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch first, from PyTorch's own index: an unpinned torch from PyPI would pull the CUDA wheels.
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"
WORKDIR /src
COPY pyproject.toml README.md ./
COPY rewind ./rewind
COPY services ./services
COPY clients ./clients
# A regular (not editable) install: the runtime stage needs only /opt/venv.
RUN pip install ".[services,policy]" \
 && python -c "import torch, services.inference; print('torch', torch.__version__)"

FROM ${PYTHON_IMAGE} AS runtime
RUN groupadd --system --gid 10001 rewind \
 && useradd --system --uid 10001 --gid rewind --create-home --home-dir /home/rewind rewind
COPY --from=builder /opt/venv /opt/venv
COPY deploy/docker/grpc_health_probe.py /usr/local/bin/grpc_health_probe.py
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    REWIND_INFERENCE_HOST=0.0.0.0 \
    REWIND_INFERENCE_PORT=50051
USER 10001:10001
WORKDIR /home/rewind
EXPOSE 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD ["python", "/usr/local/bin/grpc_health_probe.py", "--addr", "127.0.0.1:50051"]
CMD ["python", "-m", "services.inference"]
