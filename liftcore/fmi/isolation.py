"""Every run of an FMU's code, in the sandbox (:mod:`liftcore.fmi.sandbox`): the check (open, bind,
validate, smoke run) and a trip's run, each in a sandboxed child of this module (``python -m
liftcore.fmi.isolation`` inside it), with the child's own side."""

from __future__ import annotations

import io
import json
import os
import signal
import sys
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from liftcore.fmi import sandbox
from liftcore.fmi.mapping import TRIP_SCALARS, FMUImportError
from liftcore.fmi.twin import FMUTwin, describe, validate
from liftcore.physics import twin as native


def _reply_channel():
    """In the sandboxed child: the caller's reply channel (the original stdout), with fd 1 sent to
    stderr, so that whatever the FMU's code prints cannot corrupt the reply."""
    sys.stdout.flush()
    reply = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    return reply


def _smoke_signals(ft: FMUTwin, seconds: float, rate: float) -> tuple[dict[str, np.ndarray], dict[str, float | None]]:
    """The smoke run's inputs: a gentle speed reference ramp (0 -> 1 rad/s -> 0, the start of any
    ride) for ``w_ref``, zeros for other inputs, and the parameters' own start values for trip
    metadata. The ramp is there even when no input takes it: it gives the run its length."""
    n = int(round(seconds * rate)) + 1
    tt = np.arange(n) / rate
    w = np.interp(tt, [0.0, seconds / 3, 2 * seconds / 3, seconds], [0.0, 1.0, 1.0, 0.0])
    signals = {"w_ref": w, **{b.quantity: np.zeros(n) for b in ft.inputs if b.quantity != "w_ref"}}
    scalars: dict[str, float | None] = {q: None for q in TRIP_SCALARS}
    for b in ft.inputs:
        var = ft.pkg.variable(b.name)
        if b.causality == "parameter" and var.start is not None:
            scalars[b.quantity] = float(var.start) * b.factor
    return signals, scalars


def _smoke(ft: FMUTwin, seconds: float, rate: float) -> dict:
    signals, scalars = _smoke_signals(ft, seconds, rate)
    res = ft.run(signals, rate, load_kg=scalars["load_kg"], start_height=scalars["start_height_m"])
    out = {q: {"first": float(v[0]), "last": float(v[-1]), "finite": bool(np.all(np.isfinite(v)))}
           for q, v in res.outputs.items()}
    return {"ok": True, "outputs": out, "kind": ft.kind,
            "info": {k: v for k, v in res.info.items() if isinstance(v, (int, float, str))}}


def _smoke_main(argv: list[str]) -> int:
    """Sandboxed child of :func:`smoke_run`: run the FMU over a short ride, print a JSON summary."""
    path, mapping, kind, seconds, rate = argv[0], argv[1] or None, argv[2] or None, float(argv[3]), float(argv[4])
    reply = _reply_channel()
    with FMUTwin(path, mapping, kind) as ft:
        data = _smoke(ft, seconds, rate)
    reply.write((json.dumps(data) + "\n").encode())
    reply.close()
    return 0


def _check_main(argv: list[str]) -> int:
    """Sandboxed child of :func:`check`: open and bind (a line ``{"describe": ...}``), fmpy's
    validation (``{"validation": [...]}``), then the smoke run (``{"smoke": ...}``), each line
    flushed as soon as it is known, so that a crash in the smoke run still reports the rest."""
    path, mapping, kind, seconds, rate = argv[0], argv[1] or None, argv[2] or None, float(argv[3]), float(argv[4])
    reply = _reply_channel()

    def say(**line):
        reply.write((json.dumps(line) + "\n").encode())
        reply.flush()

    try:
        ft = FMUTwin(path, mapping, kind)
    except FMUImportError as exc:
        say(error=str(exc))
        return 0
    with ft:
        d = describe(ft)
        d["fmu"] = None  # the path inside the sandbox means nothing to the caller
        d["mapping_source"] = ft.mapping.source
        say(describe=d)
        say(validation=validate(path))
        say(smoke=_smoke(ft, seconds, rate))
    reply.close()
    return 0


@dataclass(frozen=True)
class SmokeResult:
    ok: bool
    message: str
    outputs: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


_SIGNALS = {"SIGSEGV": "crashed (segmentation fault)", "SIGABRT": "aborted", "SIGBUS": "crashed (bus error)",
            "SIGFPE": "crashed (floating-point exception)", "SIGKILL": "was killed (memory limit?)",
            "SIGXCPU": "used up its CPU time limit", "SIGXFSZ": "tried to write a file beyond the size limit",
            "SIGSYS": "made a system call of another architecture"}


def _files(path, mapping) -> tuple[dict[str, str], str, str]:
    """The FMU (and its mapping) as sandbox inputs: the files and the paths the child sees."""
    files = {"twin.fmu": str(path)}
    inside_mapping = ""
    if mapping:
        files["mapping.json"] = str(mapping)
        inside_mapping = sandbox.inside("mapping.json")
    return files, sandbox.inside("twin.fmu"), inside_mapping


def _child(args: list[str], what: str, timeout_s: float, memory_mb: int, *, files: dict[str, str],
           stdin: bytes | None = None, unsandboxed: bool = False) -> tuple[bytes | None, str, str]:
    """Run ``python -m liftcore.fmi.isolation ARGS`` in the sandbox (:mod:`liftcore.fmi.sandbox`) with
    an address-space and a wall-time limit. Returns (stdout, "") on success, else (stdout or None, a
    message naming the failure: crash and signal, hang, a limit, or the child's last error line, and
    the child's stderr: what the FMU itself wrote, its last 64 kB).
    :class:`~liftcore.fmi.sandbox.SandboxUnavailable` when the sandbox cannot start here."""
    limits = sandbox.Limits(timeout_s=timeout_s, memory_mb=memory_mb)
    try:
        done = sandbox.run_python("liftcore.fmi.isolation", args, files=files, stdin=stdin, limits=limits,
                                  unsandboxed=unsandboxed)
    except FileNotFoundError as exc:
        raise FMUImportError(f"no such file: {exc}") from None
    out, err = done.stdout, done.stderr.decode(errors="replace")
    if done.stopped == "timeout":
        return out or None, (f"the FMU did not finish {what} within {timeout_s:g} s of wall time (hung?); "
                             f"the run was killed"), err
    if done.stopped == "output":
        return None, f"the FMU wrote more than {limits.output_mb} MB of output in {what}; the run was killed", err
    if done.signal is not None:
        sig = signal.Signals(done.signal).name
        return out or None, f"the FMU {_SIGNALS.get(sig, 'died of ' + sig)} in {what} ({sig})", err
    if done.returncode != 0:
        lines = [ln for ln in err.strip().splitlines() if ln.strip()]
        msg = lines[-1] if lines else f"exit status {done.returncode}"
        if "MemoryError" in err or "Cannot allocate memory" in err or "std::bad_alloc" in err:
            msg = f"the FMU exceeded the {memory_mb} MB memory limit in {what} ({msg})"
        if done.returncode == 1 and lines and lines[0].startswith("bwrap:"):
            msg = f"the FMU sandbox could not start: {msg}"
        return out or None, msg.removeprefix("liftcore.fmi.isolation.FMUImportError: "), err
    return out, "", err


def _smoke_result(data: dict, seconds: float) -> SmokeResult:
    bad = [q for q, v in data["outputs"].items() if not v["finite"]]
    if bad:
        return SmokeResult(False, f"the smoke run gave non-finite outputs: {', '.join(bad)}", data["outputs"],
                           data["info"])
    return SmokeResult(True, f"{seconds:g} s smoke run ({data['kind']}) completed", data["outputs"], data["info"])


def smoke_run(path: str | os.PathLike, mapping: str | os.PathLike | None = None, kind: str | None = None, *,
              seconds: float = 0.5, rate_hz: float = 1000.0, timeout_s: float = 60.0,
              memory_mb: int = 2048, unsandboxed: bool = False) -> SmokeResult:
    """Run the FMU for ``seconds`` in the sandbox, limited to ``timeout_s`` wall time and
    ``memory_mb`` of address space: a segfault, an abort, a hang or a leak ends the child, not the caller."""
    files, fmu, mp = _files(path, mapping)
    out, problem, _ = _child(["smoke", fmu, mp, str(kind or ""), repr(float(seconds)), repr(float(rate_hz))],
                          f"a {seconds:g} s smoke run", timeout_s, memory_mb, files=files, unsandboxed=unsandboxed)
    if problem:
        return SmokeResult(False, problem)
    assert out is not None  # no problem: the child's stdout
    last = out.strip().splitlines()[-1] if out.strip() else b""
    try:
        data = json.loads(last)
    except json.JSONDecodeError:
        return SmokeResult(False, f"the smoke run printed no result (last line {last[:200]!r})")
    return _smoke_result(data, seconds)


@dataclass(frozen=True)
class CheckResult:
    """What :func:`check` found: ``error`` when the FMU or its mapping cannot be opened at all; else
    its description (:func:`describe`), fmpy's validation problems and the smoke run's verdict."""

    error: str | None
    description: dict = field(default_factory=dict)
    problems: tuple[str, ...] = ()
    smoke: SmokeResult | None = None
    log: str = ""  # what the FMU wrote on stdout and stderr (its last 64 kB)

    def reasons(self) -> list[str]:
        """Why the FMU is not usable as the twin of a trip (empty: it is)."""
        if self.error:
            return [self.error]
        d = self.description
        out = []
        if self.problems:
            out.append(f"its modelDescription has {len(self.problems)} problem(s) (fmpy validation): "
                       + "; ".join(self.problems[:5]))
        if d.get("missing_for_analysis"):
            out.append(f"it gives no {', '.join(d['missing_for_analysis'])}, which the trip analysis needs "
                       f"(map them in the mapping)")
        if self.smoke is not None and not self.smoke.ok:
            out.append(f"its smoke run failed: {self.smoke.message}")
        return out

    @property
    def usable(self) -> bool:
        return not self.reasons()


def check(path: str | os.PathLike, mapping: str | os.PathLike | None = None, kind: str | None = None, *,
          seconds: float = 0.5, rate_hz: float = 1000.0, timeout_s: float = 60.0, memory_mb: int = 2048,
          unsandboxed: bool = False) -> CheckResult:
    """Every check of an FMU as a twin, in one sandboxed run: it opens as FMI 2.0 with a binary for
    this platform, the mapping binds, fmpy's validation, the analysis' outputs, a smoke run. The
    caller never unpacks or loads the FMU itself."""
    files, fmu, mp = _files(path, mapping)
    out, problem, log = _child(["check", fmu, mp, str(kind or ""), repr(float(seconds)), repr(float(rate_hz))],
                          f"its {seconds:g} s check run", timeout_s, memory_mb, files=files,
                          unsandboxed=unsandboxed)
    lines = {}
    for raw in (out or b"").splitlines():
        try:
            lines.update(json.loads(raw))
        except (json.JSONDecodeError, TypeError, ValueError):
            continue
    if "error" in lines:
        return CheckResult(lines["error"], log=log)
    if "describe" not in lines:
        return CheckResult(problem or "the check printed no result", log=log)
    if "validation" not in lines:
        return CheckResult(f"the FMU failed its validation: {problem or 'no result'}", lines["describe"], log=log)
    smoke = SmokeResult(False, problem or "the smoke run printed no result")
    if "smoke" in lines and not problem:
        smoke = _smoke_result(lines["smoke"], seconds)
    return CheckResult(None, lines["describe"], tuple(lines["validation"]), smoke, log)


def run_isolated(path: str | os.PathLike, mapping: str | os.PathLike | None, signals: Mapping[str, np.ndarray],
                 rate_hz: float, *, load_kg: float | None = None, start_height: float | None = None,
                 kind: str | None = None, params=None, timeout_s: float = 300.0,
                 memory_mb: int = 2048, unsandboxed: bool = False, load_offset=(0.0, 0.0)) -> native.TwinResult:
    """:meth:`FMUTwin.run` in the sandbox with a wall-time and memory limit (the service's way to
    run a tenant's FMU: a crash, hang or leak fails this trip with a message, nothing else). The
    trip goes in on the child's stdin, the outputs come back on its stdout."""
    args = {"kind": kind, "rate_hz": rate_hz, "load_kg": load_kg,
            "start_height": start_height}
    buf = io.BytesIO()
    inputs = {f"in:{k}": np.asarray(v, float) for k, v in signals.items()}
    # mypy matches a ** argument to savez's keyword allow_pickle too; no key here is that one (all start "in:")
    np.savez(buf, __args__=np.array(json.dumps(args)), **inputs)  # type: ignore[arg-type]
    files, fmu, mp = _files(path, mapping)
    out, problem, _ = _child(["run", fmu, mp], f"a {len(next(iter(signals.values())))}-sample trip", timeout_s, memory_mb,
                          files=files, stdin=buf.getvalue(), unsandboxed=unsandboxed)
    if problem:
        raise FMUImportError(problem)
    assert out is not None  # no problem: the child's stdout
    try:
        with np.load(io.BytesIO(out), allow_pickle=False) as z:
            outputs = {k.removeprefix("out:"): z[k].copy() for k in z.files if k.startswith("out:")}
            info = json.loads(str(z["__info__"]))
            states = z["__states__"].copy()
    except (ValueError, OSError, KeyError, zipfile.BadZipFile) as exc:
        raise FMUImportError(f"the FMU's run gave no readable result ({exc})") from None
    n = next(iter(outputs.values())).size if outputs else len(next(iter(signals.values())))
    return native.TwinResult(
        t=np.arange(n) / rate_hz, w_ref=np.asarray(signals.get("w_ref", np.zeros(n)), float), states=states,
        outputs=outputs, state_names=tuple(info.pop("state_names", ())), params=params, rails=None,
        load_kg=float(load_kg or 0.0), load_offset=tuple(load_offset), rate_hz=rate_hz,
        internal_rate_hz=float(info.get("internal_rate_hz", rate_hz)), info=info)


def _run_main(argv: list[str]) -> int:
    """Sandboxed child of :func:`run_isolated`: the request on stdin, the reply (npz) on stdout."""
    reply = _reply_channel()
    request = sys.stdin.buffer.read()
    with np.load(io.BytesIO(request), allow_pickle=False) as z:
        args = json.loads(str(z["__args__"]))
        signals = {k.removeprefix("in:"): z[k].copy() for k in z.files if k.startswith("in:")}
    with FMUTwin(argv[0], argv[1] or None, args["kind"]) as ft:
        res = ft.run(signals, args["rate_hz"], load_kg=args["load_kg"], start_height=args["start_height"])
    info: dict[str, Any] = {k: v for k, v in res.info.items() if isinstance(v, (int, float, str, bool))}
    info["state_names"] = list(res.state_names)
    buf = io.BytesIO()
    np.savez(buf, __info__=np.array(json.dumps(info)), __states__=res.states,
             **{f"out:{k}": v for k, v in res.outputs.items()})
    reply.write(buf.getvalue())
    reply.close()
    return 0


def twin_for_log_isolated(log, params, path, mapping=None, **limits) -> native.TwinResult:
    """:func:`twin_for_log` through :func:`run_isolated`."""
    from liftcore.estimation.ekf import start_height

    try:
        h0 = start_height(log)
    except Exception:
        h0 = None
    signals = {c: np.asarray(log[c], float) for c in log.columns}
    return run_isolated(path, mapping, signals, log.meta.rate_hz, load_kg=log.meta.load_kg or 0.0,
                        start_height=h0, params=params, **limits)


if __name__ == "__main__":
    commands = {"smoke": _smoke_main, "check": _check_main, "run": _run_main}
    if len(sys.argv) >= 2 and sys.argv[1] in commands:
        try:
            sys.exit(commands[sys.argv[1]](sys.argv[2:]))
        except FMUImportError as exc:
            print(f"liftcore.fmi.isolation.FMUImportError: {exc}", file=sys.stderr)
            sys.exit(3)
    print("usage: python -m liftcore.fmi.isolation smoke|check FMU MAPPING KIND SECONDS RATE | run < IN.npz > OUT.npz",
          file=sys.stderr)
    sys.exit(2)
