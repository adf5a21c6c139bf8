# liftmon scale-out: PostgreSQL + Redis (RedisHuey dispatch) + an S3-compatible object store (MinIO) for
# the raw trips + a one-shot migration (and the bucket's creation) + the API + any number of workers:
#   docker compose up -d --scale worker=4
# The API and the workers share no volume: rows in PostgreSQL, jobs in Redis, raw trips (and tenants' twin
# FMUs and service-run studies) in the bucket, so they may run on different machines. Several API
# replicas need one LIFTMON_SESSION_SECRET (else each signs the dashboard's sessions with its own key). The embedded alternative (SQLite +
# SqliteHuey + the data directory, one command) is `liftmon serve`.
#
# One image, built from the Dockerfile (everything installed and the models compiled at build time);
# the services differ only by their command.

x-liftmon: &liftmon
  build: .
  image: liftmon:latest
  environment:
    LIFTMON_DATABASE_URL: postgresql+psycopg://liftmon:liftmon@postgres:5432/liftmon
    LIFTMON_REDIS_URL: redis://redis:6379/0
    LIFTMON_STORAGE_URL: s3://liftmon-raw/trips  # raw trip files: PUT by the API, read by the workers
    LIFTMON_S3_ENDPOINT_URL: http://minio:9000
    AWS_ACCESS_KEY_ID: liftmon
    AWS_SECRET_ACCESS_KEY: liftmon-secret  # change both (here and for minio) outside a trial
    AWS_DEFAULT_REGION: us-east-1
    LIFTMON_DATA_DIR: /data  # each container's own, not shared: upload temp files, the session key
    LIFTMON_LOG_FORMAT: json
    OPENBLAS_NUM_THREADS: "1"

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: liftmon
      POSTGRES_PASSWORD: liftmon
      POSTGRES_DB: liftmon
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U liftmon -d liftmon"]
      interval: 5s
      timeout: 3s
      retries: 20

  redis:
    image: redis:7
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20

  minio:
    image: minio/minio:latest
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: liftmon
      MINIO_ROOT_PASSWORD: liftmon-secret
    volumes:
      - rawtrips:/data  # the object store's own disk, no liftmon container mounts it
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 3s
      retries: 20

  bucket:  # one-shot: the raw-trip bucket (liftmon checks it exists at start, it never creates it)
    image: minio/mc:latest
    entrypoint: ["/bin/sh", "-c", "mc alias set local http://minio:9000 liftmon liftmon-secret && mc mb --ignore-existing local/liftmon-raw"]
    restart: "no"
    depends_on:
      minio:
        condition: service_healthy

  migrate:
    <<: *liftmon
    command: ["liftmon", "migrate"]
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy

  api:
    <<: *liftmon
    command: ["liftmon", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    ports:
      - "8000:8000"
    stop_grace_period: 35s  # serve drains requests within LIFTMON_SHUTDOWN_TIMEOUT_S (30 s)
    restart: unless-stopped
    depends_on:
      migrate:
        condition: service_completed_successfully
      bucket:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz')"]
      interval: 10s
      timeout: 5s
      retries: 10

  worker:
    <<: *liftmon
    command: ["liftmon", "worker"]
    restart: unless-stopped
    stop_signal: SIGTERM  # the worker finishes or hands back its running job, then exits
    stop_grace_period: 35s  # LIFTMON_SHUTDOWN_TIMEOUT_S (30 s) plus margin, before Docker kills
    deploy:
      replicas: 2
    depends_on:
      migrate:
        condition: service_completed_successfully
      bucket:
        condition: service_completed_successfully
      redis:
        condition: service_healthy

volumes:
  pgdata:
  rawtrips:
