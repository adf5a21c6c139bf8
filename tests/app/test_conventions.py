"""The command line's and the configuration's conventions: `liftmon --version` from the installed
metadata, help text on every option, `--json` on the commands that print results, one logging
configuration (text or JSON lines) shared with uvicorn, every LIFTMON_* variable in Settings and in
the README's table, and a clear message when a service command lacks the service's packages."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

from app import cli as app_cli
from app.core.logs import JsonFormatter, log_config
from app.core.settings import Settings, settings_table
from liftcore import cli as core_cli

ROOT = Path(__file__).resolve().parents[2]


def _parsers(parser: argparse.ArgumentParser, path=("liftmon",)):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, path + (name,))


def test_version_is_the_installed_distributions():
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_:
        app_cli.main(["--version"])
    assert exit_.value.code == 0
    assert out.getvalue().strip() == f"liftmon {metadata.version('liftmon')}"


def test_every_option_has_help_and_shows_its_default():
    parser = core_cli.build_parser(extra=[app_cli.register])
    seen = 0
    for path, p in _parsers(parser):
        for action in p._actions:
            if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            assert action.help, f"{' '.join(path)} {action.option_strings or action.dest}: no help text"
            seen += 1
        text = p.format_help()
        for action in p._actions:
            given = not (action.default is None or action.default is False or action.default == argparse.SUPPRESS)
            if action.option_strings and given \
                    and not isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
                # the default is in the help, written by the help text or appended by the formatter
                assert "default" in (p._get_formatter()._get_help_string(action) or ""), (path, action.dest)
        assert "(default: None)" not in text
    assert seen > 60


@pytest.mark.parametrize("command", ["simulate", "estimate", "study", "study-compare", "fmu", "warmup",
                                     "upload", "demo"])
def test_commands_that_print_results_take_json(command):
    parser = core_cli.build_parser(extra=[app_cli.register])
    sub = dict(_parsers(parser))[("liftmon", command)]
    assert any(a.option_strings == ["--json"] for a in sub._actions)


def test_simulate_json_prints_the_summary(tmp_path):
    out = io.StringIO()
    path = tmp_path / "t.parquet"
    with contextlib.redirect_stdout(out):
        status = core_cli.main(["simulate", "--preset", "test-bench", "--from-height", "0.4", "--to-height", "0.9",
                                "--json", "-o", str(path)])
    summary = json.loads(out.getvalue())
    assert status == 0 and summary["output"] == str(path) and summary["preset"] == "test-bench"
    assert summary["to_height_m"] == pytest.approx(0.9, abs=2e-3)


def test_json_logs_are_one_object_per_line_and_uvicorn_shares_them():
    config = log_config("info", "json")
    assert config["handlers"]["stderr"]["formatter"] == "json"
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        assert config["loggers"][name]["propagate"] and not config["loggers"][name]["handlers"]
    try:
        raise ValueError("boom")
    except ValueError:
        record = logging.LogRecord("uvicorn.error", logging.ERROR, __file__, 1, "failed %s", ("x",), sys.exc_info())
    line = JsonFormatter().format(record)
    obj = json.loads(line)
    assert (obj["level"], obj["logger"], obj["message"]) == ("ERROR", "uvicorn.error", "failed x")
    assert "ValueError: boom" in obj["exception"] and "\n" not in line
    with pytest.raises(ValueError, match="text or json"):
        log_config("info", "xml")
    assert Settings(log_format="json").log_format == "json"
    with pytest.raises(ValueError):
        Settings(log_format="yaml")


def _variables_in(paths) -> set[str]:
    found = set()
    for path in paths:
        found |= set(re.findall(r"LIFTMON_[A-Z0-9_]*[A-Z0-9]", path.read_text(errors="replace")))
    return found


def test_every_liftmon_variable_is_a_setting_and_in_the_readme_table():
    readme = (ROOT / "README.md").read_text()
    assert settings_table() in readme, "README's variable table is not current: paste app.core.settings.settings_table()"
    fields = {f"LIFTMON_{name.upper()}" for name in Settings.model_fields}
    code = [p for d in ("app", "liftcore") for p in (ROOT / d).rglob("*.py")]
    code += [ROOT / "docker-compose.yml", ROOT / "Dockerfile"]
    used = _variables_in(code)
    assert used - fields == set(), "LIFTMON_* variables read by the code but not in Settings"
    # tests and benchmarks have their own variables: listed in the README too
    harness = _variables_in([p for d in ("tests", "benchmarks") for p in (ROOT / d).rglob("*.py")])
    harness |= _variables_in([ROOT / "Makefile"])
    for var in sorted((used | harness) - {"LIFTMON_"}):
        assert f"`{var}`" in readme, f"{var} is not in the README's table"


def test_service_commands_explain_a_missing_service_extra():
    # a fresh interpreter in which fastapi, sqlalchemy and friends cannot be imported
    code = ("import sys\n"
            "class Block:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name.split('.')[0] in {'sqlalchemy', 'fastapi', 'huey', 'httpx', 'pydantic_settings'}:\n"
            "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
            "sys.meta_path.insert(0, Block())\n"
            "from app.cli import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    r = subprocess.run([sys.executable, "-c", code, "migrate"], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == 3, r.stderr
    assert "pip install 'liftmon[service]'" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-c", code, "--version"], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == 0 and r.stdout.startswith("liftmon ")
