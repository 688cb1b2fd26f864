# The local stack: Redis + inference + admin + safeguard, and the sim client under the `sim` profile.
#
#   export REWIND_TOKEN=$(python -c "import secrets; print(secrets.token_urlsafe(32))")
#   docker compose up --build -d                      # the services
#   docker compose --profile sim run --rm sim-client  # one simulated episode through the safeguard
#
# Every service requires REWIND_TOKEN (compose refuses to start without it). Ports are published on
# 127.0.0.1 only: a robot safeguard must not appear on the LAN by accident. Validated in CI with
# `docker-compose config -q` (tests/deploy/test_compose.py).

x-hardening: &hardening
  init: true
  restart: unless-stopped
  security_opt:
    - no-new-privileges:true
  cap_drop:
    - ALL

x-grpc-healthcheck: &grpc-healthcheck
  interval: 10s
  timeout: 3s
  retries: 3

services:
  redis:
    init: true
    restart: unless-stopped
    security_opt:
      - no-new-privileges:true
    image: redis:7.4.1-alpine3.20
    # Session state carries TTLs and epochs (lost state is detected and answered with HOLD), so the
    # demo runs Redis without persistence.
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 5

  inference:
    <<: *hardening
    build:
      context: .
      dockerfile: deploy/docker/inference.Dockerfile
    image: rewind/inference:${REWIND_IMAGE_TAG:-dev}
    command: ["python", "-m", "services.inference"]
    environment:
      REWIND_INFERENCE_HOST: 0.0.0.0
      REWIND_INFERENCE_PORT: "50051"
      REWIND_INFERENCE_AUTH_TOKEN: ${REWIND_TOKEN:?set REWIND_TOKEN}
      # Comma-separated checkpoint directories (inside /models); empty: the service's default model.
      REWIND_INFERENCE_POLICIES: ${REWIND_INFERENCE_POLICIES:-}
      REWIND_INFERENCE_DEVICE: cpu
    volumes:
      - ${REWIND_MODELS_DIR:-./artifacts}:/models:ro
    healthcheck:
      <<: *grpc-healthcheck
      test: ["CMD", "python", "/usr/local/bin/grpc_health_probe.py", "--addr", "127.0.0.1:50051"]
      start_period: 60s

  admin:
    <<: *hardening
    build:
      context: .
      dockerfile: deploy/docker/services.Dockerfile
    image: rewind/services:${REWIND_IMAGE_TAG:-dev}
    command: ["python", "-m", "services.admin"]
    environment:
      REWIND_ADMIN_HOST: 0.0.0.0
      REWIND_ADMIN_PORT: "8000"
      REWIND_ADMIN_AUTH_TOKEN: ${REWIND_TOKEN:?set REWIND_TOKEN}
      REWIND_ADMIN_DATA_DIR: /data
      # The safeguard's Redis: the operator's view (live sessions, history, labels) reads it.
      REWIND_ADMIN_STATE_URL: redis://redis:6379/0
    volumes:
      - admin-data:/data
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck:
      <<: *grpc-healthcheck
      test: ["CMD", "python", "/usr/local/bin/grpc_health_probe.py", "--http", "http://127.0.0.1:8000/healthz"]
      start_period: 30s

  safeguard:
    <<: *hardening
    build:
      context: .
      dockerfile: deploy/docker/services.Dockerfile
    image: rewind/services:${REWIND_IMAGE_TAG:-dev}
    command: ["python", "-m", "services.safeguard"]
    environment:
      REWIND_SAFEGUARD_HOST: 0.0.0.0
      REWIND_SAFEGUARD_PORT: "50052"
      REWIND_SAFEGUARD_AUTH_TOKEN: ${REWIND_TOKEN:?set REWIND_TOKEN}
      REWIND_SAFEGUARD_STATE_URL: redis://redis:6379/0
      # Worker processes on port 50052 (SO_REUSEPORT), sharing sessions in Redis (docs/scaling.md).
      REWIND_SAFEGUARD_WORKERS: "1"
      REWIND_SAFEGUARD_INFERENCE_TARGET: inference:50051
      REWIND_SAFEGUARD_INFERENCE_TOKEN: ${REWIND_TOKEN:?set REWIND_TOKEN}
      REWIND_SAFEGUARD_ADMIN_URL: http://admin:8000
      REWIND_SAFEGUARD_ADMIN_TOKEN: ${REWIND_TOKEN:?set REWIND_TOKEN}
    ports:
      - "127.0.0.1:50052:50052"
    depends_on:
      redis:
        condition: service_healthy
      inference:
        condition: service_healthy
      admin:
        condition: service_healthy
    healthcheck:
      <<: *grpc-healthcheck
      test: ["CMD", "python", "/usr/local/bin/grpc_health_probe.py", "--addr", "127.0.0.1:50052"]
      start_period: 30s

  sim-client:
    profiles: ["sim"]
    init: true
    security_opt:
      - no-new-privileges:true
    cap_drop:
      - ALL
    build:
      context: .
      dockerfile: deploy/docker/clients.Dockerfile
    image: rewind/clients:${REWIND_IMAGE_TAG:-dev}
    command: ["python", "-m", "clients.sim", "--safeguard", "safeguard:50052", "--episodes", "1"]
    environment:
      REWIND_TOKEN: ${REWIND_TOKEN:?set REWIND_TOKEN}
      MUJOCO_GL: egl
      PYOPENGL_PLATFORM: egl
    depends_on:
      safeguard:
        condition: service_healthy
    restart: "no"

volumes:
  admin-data:
