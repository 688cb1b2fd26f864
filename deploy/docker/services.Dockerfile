# syntax=docker/dockerfile:1.7
# The safeguard and admin services (one image, two commands); no torch. From the repository root:
#   docker build -f deploy/docker/services.Dockerfile -t rewind/services .
ARG PYTHON_IMAGE=python:3.11.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS builder
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY pyproject.toml README.md ./
COPY rewind ./rewind
COPY services ./services
COPY clients ./clients
RUN pip install ".[services]" \
 && python -c "import importlib.util as u, sys; sys.exit('torch must not be in this image' if u.find_spec('torch') else 0)"

FROM ${PYTHON_IMAGE} AS runtime
RUN groupadd --system --gid 10001 rewind \
 && useradd --system --uid 10001 --gid rewind --create-home --home-dir /home/rewind rewind \
 && mkdir -p /data && chown rewind:rewind /data
COPY --from=builder /opt/venv /opt/venv
COPY deploy/docker/grpc_health_probe.py /usr/local/bin/grpc_health_probe.py
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    REWIND_SAFEGUARD_HOST=0.0.0.0 \
    REWIND_SAFEGUARD_PORT=50052 \
    REWIND_ADMIN_HOST=0.0.0.0 \
    REWIND_ADMIN_PORT=8000
USER 10001:10001
WORKDIR /home/rewind
EXPOSE 50052 8000
# The safeguard's probe; the admin (HTTP) overrides it where it is deployed.
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD ["python", "/usr/local/bin/grpc_health_probe.py", "--addr", "127.0.0.1:50052"]
CMD ["python", "-m", "services.safeguard"]
