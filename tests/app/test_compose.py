"""docker-compose.yml is valid (compose spec schema; `docker-compose config` when installed) and wires
PostgreSQL, Redis, a migration step, the API and a scalable worker. No Docker engine runs here."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"


def _config() -> dict:
    exe = shutil.which("docker-compose")
    if exe is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("CI=true: docker-compose (Debian package) is required to validate docker-compose.yml")
        pytest.skip("docker-compose not installed")
    r = subprocess.run([exe, "-f", str(COMPOSE), "config"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    import yaml  # both docker-compose 1.x and 2.x print the resolved file as YAML

    return yaml.safe_load(r.stdout)


def test_compose_file_matches_the_compose_spec():
    exe = Path(sys.executable).with_name("check-jsonschema")
    r = subprocess.run([str(exe), "--builtin-schema", "vendor.compose-spec", str(COMPOSE)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_docker_compose_config_resolves_the_services():
    cfg = _config()
    services = cfg["services"]
    assert {"postgres", "redis", "migrate", "api", "worker"} <= set(services)
    for name in ("migrate", "api", "worker"):
        env = services[name]["environment"]
        assert env["LIFTMON_DATABASE_URL"].startswith("postgresql+psycopg://")
        assert env["LIFTMON_REDIS_URL"].startswith("redis://")
        assert env["OPENBLAS_NUM_THREADS"] == "1"
    worker = services["worker"]
    assert "container_name" not in worker and "ports" not in worker  # so `--scale worker=N` works
    # raw trips in the object store: the API and the workers share no volume
    assert {"minio", "bucket"} <= set(services)
    for name in ("migrate", "api", "worker"):
        env = services[name]["environment"]
        assert env["LIFTMON_STORAGE_URL"].startswith("s3://") and env["LIFTMON_S3_ENDPOINT_URL"] == "http://minio:9000"
        assert not services[name].get("volumes"), (name, services[name].get("volumes"))  # no shared disk
    assert "bucket" in worker["depends_on"] and "bucket" in services["api"]["depends_on"]
    assert "migrate" in worker["depends_on"] and "migrate" in services["api"]["depends_on"]


def test_services_run_the_image_the_dockerfile_builds_and_install_nothing_at_start():
    cfg = _config()
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "pip install" in dockerfile and "liftmon warmup" in dockerfile  # installed and compiled at build
    for name in ("migrate", "api", "worker"):
        svc = cfg["services"][name]
        assert Path(svc["build"]["context"]).resolve() == ROOT, name
        command = " ".join(svc["command"]) if isinstance(svc["command"], list) else svc["command"]
        assert "pip" not in command and command.startswith("liftmon "), (name, command)
        assert "/srv/liftmon" not in str(svc.get("volumes", [])), "no source mount: the image holds the code"
