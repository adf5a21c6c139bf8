"""The layers, written down and enforced (issue 22): every import of the project's own modules,
module-level and inside functions, read from the source (AST), must go down the written order.

Within ``liftcore`` and within ``app`` a unit (a subpackage or a top-level module) may import the
units of a lower layer only; ``liftcore`` never imports ``app``; ``app`` may import any of
``liftcore``. Inside the packages whose modules are themselves layered (``PACKAGES``) a module may
import the modules of its own package from a lower rank only. Imports under ``if TYPE_CHECKING:``
are type-only (nothing runs them) and are not counted. The README's package map states the same
orders (checked here too)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

#: liftcore, lowest first: each line may import the lines above it
LIFTCORE = [
    {"liftcore", "liftcore.files", "liftcore.progress", "liftcore.analysis_config"},
    {"liftcore.codegen"},
    {"liftcore.trip"},
    {"liftcore.physics"},
    {"liftcore.estimation"},
    {"liftcore.monitoring"},
    {"liftcore.calibration", "liftcore.fmi", "liftcore.study"},
    {"liftcore.analysis", "liftcore.summary"},
    {"liftcore.cli"},
]
#: app, lowest first
APP = [
    {"app", "app.core", "app.client"},
    {"app.models"},
    {"app.schemas", "app.metrics", "app.migrations"},
    {"app.dispatch"},
    {"app.services"},
    {"app.state"},
    {"app.auth"},
    {"app.jobs", "app.api", "app.web"},
    {"app.main"},
    {"app.demo"},
    {"app.cli"},
]
#: packages whose own modules are layered, lowest first
PACKAGES = {
    "liftcore.trip": [{"channels"}, {"triplog"}, {"validation", "schema"}, {"codecs"}],
    "liftcore.monitoring": [{"binning", "kernels", "coverage", "template_fit"}, {"alarm_rules", "rail_mapping"}, {"rail_defects"},
                            {"trip_result", "defect_size", "forecast"}, {"baseline"}],
    "liftcore.calibration": [{"commissioning"}, {"twin_file"}, {"preparation"}, {"fits", "load_estimate", "whatif"},
                             {"calibrate", "service_trip"}],
    "liftcore.fmi": [{"seccomp", "mapping", "structure"}, {"sandbox", "calls", "export"}, {"cs_runner", "me_runner"},
                     {"twin"}, {"isolation"}],
    "liftcore.cli": [{"common"}, {"twin_run"}, {"simulate", "estimate", "study", "fmu", "calibration", "lift", "tools"},
                     {"__main__"}],
    "app.core": [{"settings", "logs", "errors"}, {"db"}],
    "app.auth": [{"session"}, {"keys"}],
    "app.services": [{"tenants", "storage", "parameters"}, {"audit", "baselines", "lift_types", "rawstore"},
                     {"twins", "retention", "studies"},
                     {"installations", "calibrations"}, {"notifications", "twin_fmus", "history", "trips", "dashboard"},
                     {"maintenance"}, {"alarms", "exports"}],
    "app.jobs": [{"analysis", "supervisor", "deliverer"}, {"analysis_process"}, {"outcomes"}, {"trip_analysis"},
                 {"twin_jobs", "study_job"}, {"runner", "reconciler"}, {"worker"}],
}


def _rank(layers: list[set[str]], unit: str) -> int:
    for i, layer in enumerate(layers):
        if unit in layer:
            return i
    raise AssertionError(f"{unit} is in no layer of the written order: add it")


def _unit(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2])


def _module_of(path: Path, root: Path) -> str:
    mod = ".".join(path.relative_to(root).with_suffix("").parts)
    return mod[: -len(".__init__")] if mod.endswith(".__init__") else mod


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """ids of the import nodes under ``if TYPE_CHECKING:``."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            out |= {id(n) for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom))}
    return out


def imports(source: str, module: str) -> list[tuple[int, str]]:
    """(line, imported module) of every import in ``source`` (of ``module``), ``from p import x``
    counted as ``p.x`` (x may be a module), relative imports resolved, type-only ones left out."""
    tree = ast.parse(source)
    skip = _type_checking_nodes(tree)
    package = module.rsplit(".", 1)[0]
    out = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            out += [(node.lineno, f"{base}.{a.name}") for a in node.names]
    return out


def violations(source: str, module: str) -> list[str]:
    """What in ``source`` (the text of ``module``) imports against the written order."""
    bad = []
    src_unit = _unit(module)
    for line, target in imports(source, module):
        top = target.split(".")[0]
        if top not in ("liftcore", "app"):
            continue
        tgt_unit = _unit(target)
        where = f"{module}:{line} imports {target}"
        if top == "app" and module.startswith("liftcore"):
            bad.append(f"{where}: liftcore never imports app")
            continue
        if top != module.split(".")[0]:
            continue  # app -> liftcore: always allowed
        layers = LIFTCORE if top == "liftcore" else APP
        if not any(tgt_unit in layer for layer in layers):
            tgt_unit = top  # ``from liftcore import __version__``: a name of the root package
        if tgt_unit == src_unit:
            inner = PACKAGES.get(src_unit)
            if inner is None:
                continue
            src_mod = module.split(".")[2] if module.count(".") >= 2 else None
            parts = target.split(".")
            tgt_mod = parts[2] if len(parts) > 2 else None
            if src_mod is None or tgt_mod is None or src_mod == tgt_mod or not any(tgt_mod in r for r in inner):
                continue
            if _rank(inner, tgt_mod) >= _rank(inner, src_mod):
                bad.append(f"{where}: {src_unit}.{tgt_mod} is not below {src_unit}.{src_mod}")
            continue
        if _rank(layers, tgt_unit) >= _rank(layers, src_unit):
            bad.append(f"{where}: {tgt_unit} is not below {src_unit}")
    return bad


def _sources():
    for pkg in ("liftcore", "app"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            yield path, _module_of(path, ROOT)


def test_every_import_goes_down_the_written_order():
    bad = [v for path, module in _sources() for v in violations(path.read_text(), module)]
    assert not bad, "imports against the written order (tests/app/test_layers.py):\n" + "\n".join(bad)


def test_a_back_import_is_caught():
    """The check is not vacuous: imports that run back up fail it, in a function too."""
    assert violations("from liftcore.monitoring import binning\n", "liftcore.physics.twin")
    assert violations("def f():\n    from liftcore import calibration\n", "liftcore.physics.mismatch")
    assert violations("from app.jobs import runner\n", "app.services.trips")
    assert violations("import app.core.db\n", "liftcore.analysis")
    assert violations("from liftcore.monitoring.baseline import Baseline\n", "liftcore.monitoring.binning")
    assert violations("from app.api import trips\n", "app.web.pages")
    assert not violations("from liftcore.trip.codecs import read_trip\n", "liftcore.physics.sensors")
    assert not violations("if TYPE_CHECKING:\n    from app.jobs.runner import JobContext\n", "app.jobs.trip_analysis")


def test_every_unit_is_in_the_order():
    units = {_unit(m) for _, m in _sources()}
    for u in units:
        _rank(LIFTCORE if u.startswith("liftcore") else APP, u)


def _order_text(layers: list[set[str]], prefix: str) -> str:
    return " < ".join(", ".join(sorted(x.removeprefix(prefix) for x in layer if x not in ("liftcore", "app")))
                      for layer in layers if layer - {"liftcore", "app"})


def test_the_readme_states_the_order():
    readme = " ".join((ROOT / "README.md").read_text().split())
    for text in (_order_text(LIFTCORE, "liftcore."), _order_text(APP, "app.")):
        assert text in readme, f"README's package map should state the layer order: {text}"


def test_migrations_import_no_live_code():
    """A migration replays the same way for ever: it may not import the project's own modules (whose
    code changes), only SQLAlchemy and Alembic; what it needs of them it writes out (issue 22)."""
    bad = []
    for path in sorted((ROOT / "app" / "migrations" / "versions").glob("*.py")):
        module = _module_of(path, ROOT)
        bad += [f"{module}:{line} imports {t}" for line, t in imports(path.read_text(), module)
                if t.split(".")[0] in ("liftcore", "app")]
    assert not bad, "\n".join(bad)


def test_the_api_process_never_loads_the_twin_or_its_compiler(tmp_path):
    """The API process serves requests and takes uploads; the twin, numba and the compiled models are
    the workers' (~90 MB of a process, issue 25 once pulled them in through a defect's sizing): an
    app built and serving a page must not have imported them."""
    import subprocess
    import sys

    code = f"""
import sys
from fastapi.testclient import TestClient
from app.core.db import migrate
from app.core.settings import Settings
from app.main import create_app
db = "sqlite:///{tmp_path}/x.db"
migrate(db)
with TestClient(create_app(Settings(data_dir="{tmp_path}/data", database_url=db))) as c:
    assert c.get("/healthz").status_code == 200
    c.get("/api/v1/plan")
heavy = sorted(m for m in ("numba", "liftcore.physics.twin", "liftcore.estimation.ekf", "sympy") if m in sys.modules)
print(heavy)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout
