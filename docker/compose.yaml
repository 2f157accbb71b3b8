# docker compose -f docker/compose.yaml up --build        (API on http://127.0.0.1:8000)
# docker compose -f docker/compose.yaml --profile gpu up   (adds a GPU worker)
# Make a key: docker compose -f docker/compose.yaml exec api ocm keys create --tenant NAME
name: objects-can-move

x-ocm-env: &ocm-env
  OCM_DATA_DIR: /data
  OCM_DATABASE_URL: postgresql+psycopg2://ocm:ocm@postgres:5432/ocm
  OCM_BROKER_URL: redis://redis:6379/0
  OCM_AUTH: "on"
  OCM_MAX_UPLOAD_BYTES: "2147483648"
  OCM_RETENTION_DAYS: "7"
  # /metrics answers only "Authorization: Bearer $OCM_METRICS_TOKEN" (403 while it is unset)
  OCM_METRICS_TOKEN: ${OCM_METRICS_TOKEN:-}

services:
  redis:
    image: redis:7
    # noeviction: a full Redis refuses new jobs instead of silently dropping queued ones;
    # append-only: queued jobs survive a Redis restart
    command: ["redis-server", "--appendonly", "yes", "--maxmemory-policy", "noeviction"]
    volumes: ["redis:/data"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: ocm
      POSTGRES_PASSWORD: ocm
      POSTGRES_DB: ocm
    volumes: ["postgres:/var/lib/postgresql/data"]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ocm -d ocm"]
      interval: 5s
      timeout: 3s
      retries: 10

  migrate:
    build: {context: .., dockerfile: docker/Dockerfile}
    image: objects-can-move
    environment: *ocm-env
    command: ["ocm", "db", "upgrade"]
    depends_on:
      postgres: {condition: service_healthy}

  api:
    image: objects-can-move
    environment: *ocm-env
    command: ["ocm", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "2"]
    ports: ["127.0.0.1:8000:8000"]
    volumes: ["data:/data"]
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/readyz"]
      interval: 10s
      timeout: 3s
      retries: 10

  worker:
    image: objects-can-move
    environment: *ocm-env
    command: ["ocm", "worker", "--concurrency", "2"]
    volumes: ["data:/data"]
    # the hard time limit kills a job's process; give in-flight jobs time to finish on shutdown
    stop_grace_period: 2m
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.app inspect ping -d ocm@$$HOSTNAME --timeout 5 || exit 1"]
      interval: 30s
      timeout: 10s
      retries: 3
    deploy:
      replicas: 1

  # exactly one scheduler per deployment: retention, stale uploads, lost running jobs
  beat:
    image: objects-can-move
    environment: *ocm-env
    command: ["celery", "-A", "worker.app", "beat", "-s", "/data/celerybeat-schedule", "--loglevel", "INFO"]
    volumes: ["data:/data"]
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}

  worker-gpu:
    profiles: ["gpu"]
    build: {context: .., dockerfile: docker/Dockerfile, target: gpu}
    image: objects-can-move:gpu
    environment:
      <<: *ocm-env
      NVIDIA_VISIBLE_DEVICES: all
    command: ["ocm", "worker", "--concurrency", "1"]
    volumes: ["data:/data"]
    depends_on:
      migrate: {condition: service_completed_successfully}
      redis: {condition: service_healthy}
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

volumes:
  data:
  redis:
  postgres:
