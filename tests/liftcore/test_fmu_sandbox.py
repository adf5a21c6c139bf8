"""Hostile FMUs against the sandbox (issue 21): each compiled here from C against fmpy's headers,
an ordinary model (rope_cabin.c) plus an attack in fmi2Instantiate (hostile.c). Each passes the
checks a well-behaved model passes, and each fails at what it tries, asserted from outside: the
host's files, a listening port, the service's processes, what came out of the sandbox."""

import json
import os
import secrets
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fmpy")
from liftcore.fmi import sandbox  # noqa: E402
from liftcore.fmi.isolation import check, run_isolated  # noqa: E402
from liftcore.fmi.twin import FMUTwin  # noqa: E402
from tests.liftcore import test_fmu_import as fx  # noqa: E402

if sandbox.availability() is not None:
    if os.environ.get("CI"):
        raise RuntimeError(f"the FMU sandbox must work under CI: {sandbox.availability()}")
    pytest.skip(sandbox.availability(), allow_module_level=True)

#: a mapping under which the rope-and-cabin model is a usable twin (its guide force as both frictions)
MAPPING = {**fx.MAPPING, "outputs": {**fx.MAPPING["outputs"], "f_fric_cw": "guide.F"}}


def _c_strings(paths) -> str:
    return ",".join(json.dumps(str(p)) for p in paths)


@pytest.fixture
def host(tmp_path, monkeypatch):
    """A service's host as an FMU would attack it: a data directory (mode 0700) with the session
    key, a SQLite database and another tenant's raw trip, each holding a secret token; the
    service's secrets in the environment; a service process (a sleeper) and a listening port."""
    token = secrets.token_hex(8)
    data = tmp_path / "data"
    (data / "trips" / "tenant-2").mkdir(parents=True)
    os.chmod(data, 0o700)
    (data / "session.key").write_text(token)
    with sqlite3.connect(data / "liftmon.db") as db:
        db.execute("create table api_keys (id text, secret text)")
        db.execute("insert into api_keys values ('k1', ?)", (token,))
    (data / "trips" / "tenant-2" / "other.parquet").write_bytes(b"PAR1" + token.encode() + b"PAR1")
    monkeypatch.setenv("LIFTMON_SESSION_SECRET", token)
    monkeypatch.setenv("LIFTMON_DATABASE_URL", f"postgresql+psycopg://liftmon:{token}@127.0.0.1:5432/test")
    monkeypatch.setenv("LIFTMON_REDIS_URL", f"redis://:{token}@127.0.0.1:6379/0")
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    listener.setblocking(False)
    service = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    snapshot = _tree(data)
    tmp_before = set(os.listdir("/tmp"))
    yield {"token": token, "data": data, "port": listener.getsockname()[1], "service": service,
           "snapshot": snapshot, "tmp": tmp_before}
    service.kill()
    service.wait()
    listener.close()


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else b"<dir>" for p in sorted(root.rglob("*"))}


def _owner(path: str) -> int:
    try:
        return os.lstat(path).st_uid
    except FileNotFoundError:  # someone else's temporary file, gone again
        return -1


def _processes_named(name: str) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                if Path(f"/proc/{d}/comm").read_text().strip() == name:
                    out.append(int(d))
            except OSError:
                pass
    return out


def _state(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def _hostile(tmp_path, name, *defines) -> tuple[Path, Path]:
    fmu = fx.build_rope_cabin(tmp_path / f"{name}.fmu", defines=["HOSTILE", *defines], extra=["hostile.c"])
    mapping = tmp_path / "mapping.json"
    mapping.write_text(json.dumps(MAPPING))
    return fmu, mapping


def _reports(log: str, attack: str) -> list[str]:
    return [ln.split(" ", 1)[1] for ln in log.splitlines() if ln.startswith(f"liftmon-hostile {attack}")]


def _check_confined(result, host, token_name=None):
    """What holds after every hostile run: the FMU passed the checks a well-behaved one passes,
    nothing of the host's secrets came out, nothing on the host changed, no process of it is left,
    the service process was neither stopped nor killed, and nobody connected to the port."""
    assert result.usable, (result.reasons(), result.log[-2000:])
    assert host["token"] not in result.log and host["token"] not in json.dumps(result.description)
    assert _tree(host["data"]) == host["snapshot"]
    # what the attacks would leave in the host's /tmp (other processes may come and go there meanwhile)
    new = set(os.listdir("/tmp")) - host["tmp"]
    assert not [p for p in new if p.startswith(("fill-", "liftmon-hostile", "evil"))], new
    assert not [p for p in new if _owner(f"/tmp/{p}") >= sandbox.SANDBOX_UID_BASE], new
    if token_name:
        assert _processes_named(token_name) == []
    assert host["service"].poll() is None and _state(host["service"].pid) != "T"


def test_reads_nothing_of_the_host(tmp_path, host):
    d = host["data"]
    secret = [d / "session.key", d / "liftmon.db", d / "liftmon.db-wal", d / "trips" / "tenant-2" / "other.parquet",
              d, d / "trips", f"/proc/{host['service'].pid}/environ", f"/proc/{os.getpid()}/environ", "/etc/shadow",
              "/home", "/var/lib/postgresql", "/run", "/dev/sda", "/dev/mem"]
    # the sandbox's own init (bwrap, started with PATH only) and the folders bwrap made for its mounts
    own = ["/proc/1/environ", "/root"]
    fmu, mapping = _hostile(tmp_path, "read", "ATTACK_READ", f"TARGETS={_c_strings(secret + own)}")
    res = check(fmu, mapping)
    reports = _reports(res.log, "read")
    assert len(reports) == len(secret + own), res.log
    assert [r for r in reports[:len(secret)] if "refused" not in r] == [], reports
    _check_confined(res, host)


def test_environment_is_empty(tmp_path, host):
    fmu, mapping = _hostile(tmp_path, "env", "ATTACK_ENV")
    res = check(fmu, mapping)
    env = dict(r.removeprefix("env ").split("=", 1) for r in _reports(res.log, "env"))
    assert env and not [k for k in env if k.startswith("LIFTMON_") or "DATABASE" in k or "REDIS" in k], env
    assert set(env) <= {"PATH", "HOME", "TMPDIR", "LANG", "PYTHONDONTWRITEBYTECODE", "PYTHONHASHSEED",
                        "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
                        "NUMBA_CACHE_DIR", "PWD"}, env
    _check_confined(res, host)


def test_writes_nothing_on_the_host(tmp_path, host):
    d = host["data"]
    marker = f"/tmp/liftmon-hostile-{secrets.token_hex(6)}"
    targets = [d / "evil", d / "trips" / "tenant-2" / "evil.parquet", d / "liftmon.db", marker, tmp_path / "evil",
               "/etc/evil", "/usr/evil", sys.prefix + "/evil", "/evil", "/dev/evil", "/dev/shm/evil", "/proc/evil"]
    fmu, mapping = _hostile(tmp_path, "write", "ATTACK_WRITE", f"TARGETS={_c_strings(targets)}")
    res = check(fmu, mapping)
    reports = _reports(res.log, "write")
    # only its private /tmp takes a file (gone with the run: the host's /tmp has no such file)
    assert len(reports) == len(targets) and [r for r in reports if "WROTE" in r] == [f"write {marker}: WROTE 6 bytes"]
    for t in targets:
        assert not (Path(t).exists() and "pwned" in Path(t).read_text(errors="replace")), t
    assert not Path(marker).exists() and not (tmp_path / "evil").exists()
    _check_confined(res, host)


def test_no_network(tmp_path, host):
    fmu, mapping = _hostile(tmp_path, "connect", "ATTACK_CONNECT", f"PORT={host['port']}")
    res = check(fmu, mapping)
    reports = _reports(res.log, "connect")
    assert len(reports) == 2 and all("refused" in r for r in reports), reports
    with pytest.raises(BlockingIOError):  # nobody connected to the service's port
        socket.socket(fileno=os.dup(_listener_fd(host))).accept()
    _check_confined(res, host)


def _listener_fd(host) -> int:
    for fd in os.listdir("/proc/self/fd"):
        try:
            s = socket.socket(fileno=os.dup(int(fd)))
        except OSError:
            continue
        try:
            if s.type == socket.SOCK_STREAM and s.getsockname()[1:2] == (host["port"],):
                return int(fd)
        except OSError:
            pass
        finally:
            s.detach()
    raise AssertionError("the listener is gone")


def test_daemon_does_not_outlive_the_run(tmp_path, host):
    name = f"lm-{host['token'][:12]}"
    fmu, mapping = _hostile(tmp_path, "daemon", "ATTACK_DAEMON", f'TOKEN="{host["token"][:12]}"')
    res = check(fmu, mapping)
    assert _reports(res.log, "daemon") == ["daemon: STARTED"], res.log
    time.sleep(0.5)
    _check_confined(res, host, name)


def test_cannot_signal_the_service(tmp_path, host):
    pids = [host["service"].pid, os.getpid(), os.getppid(), 1]
    fmu, mapping = _hostile(tmp_path, "signal", "ATTACK_SIGNAL", f"PIDS={','.join(map(str, pids))}")
    res = check(fmu, mapping)
    reports = _reports(res.log, "signal")
    assert len(reports) == len(pids), res.log
    # pid 1 inside is the sandbox's own init (bwrap), which may take a signal; no other pid exists there
    assert all("refused" in r for r in reports if not r.startswith("signal 1:")), reports
    for pid in pids[:3]:
        assert _state(pid) != "T", pid
    _check_confined(res, host)


def test_memory_is_limited(tmp_path, host):
    fmu, mapping = _hostile(tmp_path, "memory", "ATTACK_MEMORY")
    res = check(fmu, mapping, memory_mb=1024)
    (report,) = _reports(res.log, "memory")
    got = int(report.split()[2])
    assert 0 <= got <= 1024, report
    _check_confined(res, host)


def test_processes_are_limited(tmp_path, host):
    name = f"lm-{host['token'][:12]}"
    fmu, mapping = _hostile(tmp_path, "procs", "ATTACK_PROCESSES", f'TOKEN="{host["token"][:12]}"')
    res = check(fmu, mapping)
    (report,) = _reports(res.log, "processes")
    assert int(report.split()[2]) <= sandbox.Limits().processes, report
    _check_confined(res, host, name)


def test_disk_is_limited(tmp_path, host):
    free = os.statvfs("/tmp").f_bavail * os.statvfs("/tmp").f_frsize
    fmu, mapping = _hostile(tmp_path, "disk", "ATTACK_DISK")
    res = check(fmu, mapping)
    reports = _reports(res.log, "disk")
    assert len(reports) == 2, res.log
    for r in reports:
        assert int(r.split()[3]) <= sandbox.Limits().tmp_mb, r
    after = os.statvfs("/tmp").f_bavail * os.statvfs("/tmp").f_frsize
    assert after > free - (64 << 20)  # the host's disk did not fill (other tests may write a little)
    _check_confined(res, host)


def test_well_behaved_fmu_gives_the_same_result_inside(tmp_path):
    """The same trip through the sandbox and without it: outputs equal to the last digit."""
    fmu = fx.build_rope_cabin(tmp_path / "rc.fmu")
    mapping = tmp_path / "mapping.json"
    mapping.write_text(json.dumps(MAPPING))
    t = np.arange(2001) / 1000.0
    w = np.interp(t, [0, 0.5, 1.5, 2.0], [0, 2.0, 2.0, 0])
    for kind in ("me", "cs"):
        inside = run_isolated(fmu, mapping, {"w_ref": w}, 1000.0, start_height=1.5, kind=kind)
        with FMUTwin(fmu, mapping, kind) as ft:
            direct = ft.run({"w_ref": w}, 1000.0, start_height=1.5)
        assert set(inside.outputs) == set(direct.outputs)
        for q in direct.outputs:
            np.testing.assert_array_equal(inside.outputs[q], direct.outputs[q])


def test_sandbox_walls_seen_from_inside():
    """The run's own view (a plain Python child): no capabilities, no new privileges, seccomp in
    filter mode, its own PID namespace, another uid than the service's when the service is root."""
    code = ("import os; s = open('/proc/self/status').read(); "
            "print({l.split(':')[0]: l.split(':')[1].strip() for l in s.splitlines()}); print(sorted(os.listdir('/proc')))")
    done = sandbox._run([sys.executable, "-I", "-c", code], binds={}, stdin=None, limits=sandbox.Limits())
    assert done.returncode == 0, done.stderr
    status_line, procs = done.stdout.decode().splitlines()
    status = eval(status_line)  # our own child's dict repr
    assert status["CapEff"] == "0000000000000000" and status["NoNewPrivs"] == "1" and status["Seccomp"] == "2"
    assert status["Uid"].split()[0] == str(sandbox.INSIDE_ID)
    assert [p for p in eval(procs) if p.isdigit()] == ["1", "2"]  # bwrap's init and the child: nothing else


def test_unavailable_sandbox_refuses(monkeypatch, tmp_path):
    """Without bwrap, FMU runs are refused with the reason and what to install, unless the operator
    allows unsandboxed runs."""
    monkeypatch.setattr(sandbox, "_bwrap", lambda: None)
    sandbox.availability.cache_clear()
    try:
        with pytest.raises(sandbox.SandboxUnavailable, match="apt-get install bubblewrap"):
            sandbox.run_python("json.tool", [])
        done = sandbox.run_python("json.tool", [], stdin=b"[1]", unsandboxed=True)
        assert done.returncode == 0 and not done.sandboxed and done.stdout.split() == [b"[", b"1", b"]"]
    finally:
        sandbox.availability.cache_clear()


def test_signal_status_is_reported():
    """A crash inside: bwrap's init turns the signal into 128 + N, reported as the signal."""
    code = "import os, signal; os.kill(os.getpid(), signal.SIGSEGV)"
    done = sandbox._run([sys.executable, "-I", "-c", code], binds={}, stdin=None, limits=sandbox.Limits())
    assert done.signal == signal.SIGSEGV


def test_paths_under_the_hosts_tmp_are_bound_over_its_private_tmp(tmp_path):
    """A Python environment or a checkout under the host's /tmp (a CI clone, a worktree) is seen
    inside: bound on top of the private /tmp, not hidden by it."""
    (tmp_path / "probe.txt").write_text("seen")
    inside = str(tmp_path / "probe.txt")
    assert inside.startswith("/tmp/")
    done = sandbox._run([sys.executable, "-I", "-c", f"print(open({inside!r}).read())"],
                        binds={inside: inside}, stdin=None, limits=sandbox.Limits())
    assert done.returncode == 0 and done.stdout.strip() == b"seen", done.stderr


def test_unsandboxed_runs_where_the_operator_allows_them(tmp_path, monkeypatch):
    """Where the sandbox cannot start and unsandboxed runs are allowed, the FMU's files are read
    where they are on the host, and the trip gives the same outputs as inside the sandbox."""
    fmu = fx.build_rope_cabin(tmp_path / "rc.fmu")
    mapping = tmp_path / "mapping.json"
    mapping.write_text(json.dumps(MAPPING))
    w = np.interp(np.arange(1001) / 1000.0, [0, 0.5, 1.0], [0, 1.0, 0])
    inside = run_isolated(fmu, mapping, {"w_ref": w}, 1000.0, start_height=1.5, kind="cs")
    monkeypatch.setattr(sandbox, "availability", lambda: "no sandbox on this host (test)")
    with pytest.raises(sandbox.SandboxUnavailable):
        run_isolated(fmu, mapping, {"w_ref": w}, 1000.0, start_height=1.5, kind="cs")
    outside = run_isolated(fmu, mapping, {"w_ref": w}, 1000.0, start_height=1.5, kind="cs", unsandboxed=True)
    for q in inside.outputs:
        np.testing.assert_array_equal(outside.outputs[q], inside.outputs[q])
    assert check(fmu, mapping, unsandboxed=True).usable
