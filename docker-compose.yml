# paintlab in production: PostgreSQL, Redis, a one-shot migration, the API, workers (scale with
# `docker compose up --scale worker=4`), the scheduler and the rig daemon; the simulated dome
# runs under the `sim` profile (`docker compose --profile sim up`). docs/deploy.md explains it.
#
# Configuration comes from the environment (or an .env file beside this one; see .env.example).
# Nothing secret has a default: the services refuse to start without POSTGRES_PASSWORD and
# PAINTLAB_SECRET_KEY (the API checks the key's strength in production).

x-paintlab: &paintlab
  image: paintlab:${PAINTLAB_VERSION:-latest}
  build: .
  restart: unless-stopped
  environment: &paintlab-env
    PAINTLAB_ENVIRONMENT: production
    PAINTLAB_DATABASE_URL: postgresql+psycopg://paintlab:${POSTGRES_PASSWORD:-}@postgres:5432/paintlab
    PAINTLAB_REDIS_URL: redis://redis:6379/0
    PAINTLAB_SECRET_KEY: ${PAINTLAB_SECRET_KEY:-}
    PAINTLAB_DATA_DIR: /data
  volumes:
    - paintlab-data:/data
  depends_on: &after-migration
    migrate:
      condition: service_completed_successfully
    redis:
      condition: service_healthy

services:
  postgres:
    image: postgres:16-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: paintlab
      POSTGRES_DB: paintlab
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U paintlab -d paintlab"]
      interval: 5s
      timeout: 5s
      retries: 12

  redis:
    image: redis:7-bookworm
    restart: unless-stopped
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 12

  migrate:
    <<: *paintlab
    restart: "no"
    command: ["paintlab", "db", "upgrade"]
    depends_on:
      postgres:
        condition: service_healthy

  api:
    <<: *paintlab
    command: ["paintlab", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *paintlab-env
      PAINTLAB_RIG_MONITOR: "1"
      PAINTLAB_PROCESSES: "${PAINTLAB_PROCESSES:-2}"
    ports:
      - "${PAINTLAB_PORT:-8000}:8000"
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s

  worker:
    <<: *paintlab
    command: ["paintlab", "worker"]
    stop_grace_period: 60s

  scheduler:
    <<: *paintlab
    command: ["paintlab", "scheduler"]

  rig:
    <<: *paintlab
    command: ["sh", "-c",
              "exec paintlab rig daemon --controller \"$$PAINTLAB_RIG_CONTROLLER\" --spool /data/spool
               --captures /data/captures --cameras \"$$PAINTLAB_RIG_CAMERAS\" --listen 0.0.0.0:7020"]
    environment:
      <<: *paintlab-env
      PAINTLAB_RIG_CONTROLLER: ${PAINTLAB_RIG_CONTROLLER:-tcp://dome-sim:5020}
      PAINTLAB_RIG_CAMERAS: ${PAINTLAB_RIG_CAMERAS:-151}
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7020), 3).close()"]
      interval: 10s
      timeout: 5s
      retries: 6

  dome-sim:
    <<: *paintlab
    profiles: ["sim"]
    command: ["sh", "-c",
              "exec paintlab rig sim --tcp 0.0.0.0:5020 --spool /data/spool --cameras \"$$PAINTLAB_RIG_CAMERAS\"
               --frame 160x120"]
    environment:
      <<: *paintlab-env
      PAINTLAB_RIG_CAMERAS: ${PAINTLAB_RIG_CAMERAS:-151}
    depends_on: {}
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 5020), 3).close()"]
      interval: 10s
      timeout: 5s
      retries: 6

volumes:
  paintlab-data:
  postgres-data:
  redis-data:
