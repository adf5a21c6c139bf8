"""The wheel is the whole service: it carries the migrations and the dashboard's top-level frontend/
(installed as app/frontend), and the dashboard served from the installed tree, away from the source
checkout, reads its templates and assets from there."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SOURCES = ("pyproject.toml", "setup.py", "README.md", "liftcore", "app", "frontend")

# run inside the unpacked wheel: the dashboard's directory, and a page and an asset served from it
SERVE = """
import sys
from fastapi.testclient import TestClient
import app.web
from app.main import create_app
from app.core.settings import Settings
print(app.web.FRONTEND)
client = TestClient(create_app(Settings(data_dir=sys.argv[1])))
login, css = client.get("/login"), client.get("/static/app.css")
print(login.status_code, "Sign in" in login.text, css.status_code, len(css.content))
"""


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    """What the wheel holds: setuptools' build_py of a copy of the sources (bdist_wheel packs exactly
    this tree for a pure-Python package; build_py runs offline and needs no `wheel` package)."""
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:  # a copy, so the build's files stay out of the checkout
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(ROOT / name, src / name)
    out = tmp_path_factory.mktemp("site")
    r = subprocess.run([sys.executable, "setup.py", "-q", "build_py", "--build-lib", str(out)], cwd=src,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return out


def test_the_wheel_ships_the_frontend_and_the_migrations(built):
    names = {p.relative_to(built).as_posix() for p in built.rglob("*") if p.is_file()}
    frontend = [p.relative_to(ROOT / "frontend").as_posix() for p in (ROOT / "frontend").rglob("*")
                if p.is_file() and "__pycache__" not in p.parts]
    assert "templates/base.html" in frontend and "static/app.js" in frontend
    missing = [f for f in frontend if f"app/frontend/{f}" not in names]
    assert not missing, f"not in the wheel: {missing}"
    migrations = [p.name for p in (ROOT / "app" / "migrations" / "versions").glob("*.py")]
    assert migrations and all(f"app/migrations/versions/{m}" in names for m in migrations)
    assert not (built / "frontend").exists()  # no top-level 'frontend' package


def test_an_installed_wheel_serves_the_dashboard_from_inside_the_package(built, tmp_path):
    site = built
    env = {**os.environ, "PYTHONPATH": str(site)}
    r = subprocess.run([sys.executable, "-c", SERVE, str(tmp_path / "data")], capture_output=True, text=True,
                       cwd=tmp_path, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    where, served = r.stdout.strip().splitlines()[-2:]
    assert Path(where) == site / "app" / "frontend"
    css = (ROOT / "frontend" / "static" / "app.css").stat().st_size
    assert served == f"200 True 200 {css}"
