# liftmon scale-out: PostgreSQL + Redis (RedisHuey dispatch) + a one-shot migration + the API + any
# number of workers:   docker compose up -d --scale worker=4
# The embedded alternative (SQLite + SqliteHuey, one command) is `liftmon serve`.
#
# One image, built from the Dockerfile (everything installed and the models compiled at build time);
# the services differ only by their command.

x-liftmon: &liftmon
  build: .
  image: liftmon:latest
  environment:
    LIFTMON_DATABASE_URL: postgresql+psycopg://liftmon:liftmon@postgres:5432/liftmon
    LIFTMON_REDIS_URL: redis://redis:6379/0
    LIFTMON_DATA_DIR: /data
    LIFTMON_LOG_FORMAT: json
    OPENBLAS_NUM_THREADS: "1"
  volumes:
    - trips:/data  # raw trip files: written by the API, read by the workers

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
      redis:
        condition: service_healthy

volumes:
  pgdata:
  trips:
