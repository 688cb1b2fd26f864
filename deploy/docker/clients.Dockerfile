# syntax=docker/dockerfile:1.7
# Edge clients: the sim client (MuJoCo, headless EGL) and the robot client (python-can). No torch:
# clients only speak the wire contract. From the repository root:
#   docker build -f deploy/docker/clients.Dockerfile -t rewind/clients .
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
# PyYAML for .yaml robot configs (JSON needs nothing).
RUN pip install ".[sim,robot]" "pyyaml>=6" \
 && python -c "import importlib.util as u, sys; sys.exit('torch must not be in the clients image' if u.find_spec('torch') else 0)"

FROM ${PYTHON_IMAGE} AS runtime
# Mesa's EGL/OSMesa for headless MuJoCo rendering (software llvmpipe without a GPU).
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      libegl1 libgl1 libglx-mesa0 libegl-mesa0 libosmesa6 \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 rewind \
 && useradd --system --uid 10001 --gid rewind --create-home --home-dir /home/rewind rewind
COPY --from=builder /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl
USER 10001:10001
WORKDIR /home/rewind
CMD ["python", "-m", "clients.sim"]
