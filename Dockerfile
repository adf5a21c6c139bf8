# liftmon service image: the API (`liftmon serve --workers 0`), the workers (`liftmon worker`) and the
# migration step (`liftmon migrate`) all run from it; docker-compose.yml builds it. Everything is
# installed and the twin and the default estimation model are compiled at build time, so a container
# starts serving in seconds and nothing is installed when it starts. Every compiled-code cache (ours and
# numba's) is under /opt/liftmon-cache, writable by the unprivileged user the services run as.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OPENBLAS_NUM_THREADS=1 \
    LIFTMON_CACHE_DIR=/opt/liftmon-cache \
    NUMBA_CACHE_DIR=/opt/liftmon-cache/numba \
    LIFTMON_DATA_DIR=/data

# gcc: `liftmon fmu` compiles the FMU's C code (numba itself needs no compiler); bubblewrap and
# libseccomp2: the sandbox every tenant's FMU runs in (the container needs user namespaces: see README)
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev bubblewrap libseccomp2 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /srv/liftmon
COPY pyproject.toml setup.py README.md ./
COPY liftcore liftcore
COPY app app
COPY frontend frontend
# a normal install: the wheel carries the migrations (app/migrations) and the dashboard's templates
# and assets (frontend/, installed as app/frontend); the source tree is removed after it
RUN pip install '.[service]' \
    && rm -rf /srv/liftmon/* \
    && useradd --system --uid 10001 --home-dir /srv/liftmon liftmon \
    && mkdir -p /data "$LIFTMON_CACHE_DIR" \
    && liftmon warmup \
    && chown -R liftmon /data "$LIFTMON_CACHE_DIR"

USER liftmon
VOLUME ["/data"]
EXPOSE 8000
CMD ["liftmon", "serve", "--host", "0.0.0.0", "--workers", "0"]
