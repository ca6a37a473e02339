# meshrag in distributed mode on one host: broker, database, object store, one worker per queue.
# `docker compose up --scale worker-front=2` adds front workers; add one gpu service per device.
# Each worker names its node QUEUE@<container hostname>, the name its health check pings.
x-meshrag-env: &meshrag-env
  MESHRAG_BROKER_URL: redis://redis:6379/0
  MESHRAG_RESULT_BACKEND: redis://redis:6379/1
  MESHRAG_DATABASE_URL: postgresql+psycopg://meshrag:meshrag@postgres:5432/meshrag
  MESHRAG_BLOB_URL: s3://meshrag-blobs/
  MESHRAG_S3_ENDPOINT_URL: http://minio:9000
  AWS_ACCESS_KEY_ID: meshrag
  AWS_SECRET_ACCESS_KEY: meshrag-secret
  AWS_DEFAULT_REGION: us-east-1
  MESHRAG_TASK_SENT_EVENTS: "1"

x-meshrag-worker: &meshrag-worker
  build: .
  image: meshrag:latest
  environment: *meshrag-env
  restart: unless-stopped
  depends_on:
    redis: { condition: service_healthy }
    postgres: { condition: service_healthy }
    minio-init: { condition: service_completed_successfully }

services:
  redis:
    image: redis:7
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 10

  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: meshrag
      POSTGRES_PASSWORD: meshrag
      POSTGRES_DB: meshrag
    volumes: ["pgdata:/var/lib/postgresql/data"]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U meshrag"]
      interval: 5s
      retries: 10

  minio:
    image: minio/minio:latest
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: meshrag
      MINIO_ROOT_PASSWORD: meshrag-secret
    volumes: ["blobs:/data"]
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      retries: 10

  minio-init:
    image: minio/mc:latest
    depends_on:
      minio: { condition: service_healthy }
    entrypoint: >
      sh -c "mc alias set local http://minio:9000 meshrag meshrag-secret &&
             mc mb --ignore-existing local/meshrag-blobs"

  worker-front:
    <<: *meshrag-worker
    command: ["meshrag", "worker", "--queues", "front", "--concurrency", "2", "--events",
              "--hostname", "front@%h"]
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.tasks inspect ping -d front@$$HOSTNAME || exit 1"]
      interval: 30s

  worker-gpu:
    <<: *meshrag-worker
    # one process per GPU; CUDA is initialised only in the worker child
    command: ["meshrag", "worker", "--queues", "gpu", "--concurrency", "1", "--events",
              "--hostname", "gpu@%h"]
    environment:
      <<: *meshrag-env
      CUDA_VISIBLE_DEVICES: "0"
      # built once per worker process, in the child, before the first task
      MESHRAG_PRELOAD: "generator:meshanything_v2"
      MESHRAG_LOG_FORMAT: json
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["0"]
              capabilities: [gpu]
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.tasks inspect ping -d gpu@$$HOSTNAME || exit 1"]
      interval: 30s

  worker-finalize:
    <<: *meshrag-worker
    command: ["meshrag", "worker", "--queues", "finalize", "--concurrency", "2", "--events",
              "--hostname", "finalize@%h"]
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.tasks inspect ping -d finalize@$$HOSTNAME || exit 1"]
      interval: 30s

  flower:
    image: meshrag:latest
    command: ["celery", "-A", "worker.tasks", "flower", "--port=5555"]
    environment: *meshrag-env
    ports: ["5555:5555"]
    depends_on:
      redis: { condition: service_healthy }
      worker-front: { condition: service_started }

volumes:
  pgdata:
  blobs:
