# liftmon scale-out: PostgreSQL + Redis (RedisHuey dispatch) + a one-shot install and migration +
# the API + any number of workers:   docker compose up -d --scale worker=4
# The embedded alternative (SQLite + SqliteHuey, one command) is `liftmon serve`.
#
# No image is built: `install` puts liftmon and its dependencies into the `venv` volume from the
# checked-out source (mounted read-only), the other services run from that volume.

x-liftmon: &liftmon
  image: python:3.11-slim
  working_dir: /srv/liftmon
  environment:
    LIFTMON_DATABASE_URL: postgresql+psycopg://liftmon:liftmon@postgres:5432/liftmon
    LIFTMON_REDIS_URL: redis://redis:6379/0
    LIFTMON_DATA_DIR: /data
    LIFTMON_CACHE_DIR: /opt/venv/liftmon-cache
    OPENBLAS_NUM_THREADS: "1"
    PATH: /opt/venv/bin:/usr/local/bin:/usr/bin:/bin
  volumes:
    - .:/srv/liftmon
    - venv:/opt/venv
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

  install:
    <<: *liftmon
    command: ["sh", "-c", "python -m venv /opt/venv && /opt/venv/bin/pip install --quiet /srv/liftmon && /opt/venv/bin/liftmon warmup"]
    restart: "no"

  migrate:
    <<: *liftmon
    command: ["python", "-m", "app.cli", "migrate"]
    restart: "no"
    depends_on:
      install:
        condition: service_completed_successfully
      postgres:
        condition: service_healthy

  api:
    <<: *liftmon
    command: ["uvicorn", "app.main:create_app", "--factory", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"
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
    command: ["python", "-m", "app.cli", "worker"]
    restart: unless-stopped
    stop_signal: SIGINT  # huey finishes the running job, then exits
    deploy:
      replicas: 2
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy

volumes:
  pgdata:
  venv:
  trips:
