"""`liftmon serve --demo` (embedded: SQLite + SqliteHuey + worker processes) driven over real HTTP:
demo fleet with rail faults, `liftmon upload` re-runs, the upload cap on a real socket, shutdown."""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from app.cli import upload_file
from tests.app.factories import trip_bytes
from tests.app.processes import kill_all, service_processes

ROOT = Path(__file__).resolve().parents[2]
CAP = 1024 * 1024


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(env, *args, timeout=120):
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture
def served(tmp_path):
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("LIFTMON_")}
    env.update({"LIFTMON_DATA_DIR": str(tmp_path / "data"), "LIFTMON_MAX_UPLOAD_BYTES": str(CAP),
                "LIFTMON_RECONCILE_INTERVAL_S": "1", "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"})
    log = (tmp_path / "serve.log").open("wb")
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--workers", "2",
                             "--demo", "--demo-trips", "3"],
                            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()
            assert time.monotonic() < deadline, "serve did not become ready"
            time.sleep(0.3)
        yield url, env, proc, tmp_path / "serve.log"
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(40)
            except subprocess.TimeoutExpired:
                pass
        # every process of the service (its own session; workers run in their own process groups)
        kill_all(service_processes(proc.pid, f"LIFTMON_DATA_DIR={env['LIFTMON_DATA_DIR']}"))
        if proc.poll() is None:
            proc.wait(10)


def test_serve_demo_fleet_upload_cap_and_shutdown(served, tmp_path):
    """`liftmon serve --demo`: one command, and the fleet fills with analysed trips."""
    url, env, proc, log_path = served
    deadline = time.monotonic() + 120
    key = None
    while key is None:
        for line in log_path.read_text(errors="replace").splitlines():
            if "demo tenant admin key (shown once):" in line:
                key = line.rsplit(" ", 1)[1]
        assert time.monotonic() < deadline, "serve --demo printed no key"
        time.sleep(0.3)
    assert log_path.read_text().count(key) == 1  # printed once, never logged again
    client = httpx.Client(headers={"X-API-Key": key}, timeout=30)
    while True:  # every demo trip analysed
        fleet = client.get(f"{url}/api/v1/fleet").json()["items"]
        counts = [len(client.get(f"{url}/api/v1/installations/{e['installation']['id']}/kpis").json()["items"])
                  for e in fleet]
        if len(fleet) == 4 and counts == [3] * 4:
            break
        assert time.monotonic() < deadline + 120, f"demo trips were not analysed: {counts}"
        time.sleep(0.5)
    fleet = client.get(f"{url}/api/v1/fleet").json()["items"]
    assert fleet[0]["installation"]["name"] in ("demo-bench-joint-1.25", "demo-bench-joint-0.625")  # worst
    fleet = [e for e in fleet if e["installation"]["name"] == "demo-bench-joint-1.25"] + [
        e for e in fleet if e["installation"]["name"] != "demo-bench-joint-1.25"]
    assert abs(fleet[0]["latest"][0]["max_deviation_height"] - 1.25) <= 0.05
    alarms = fleet[0]["open_alarms"]
    assert alarms, "the misaligned joint must raise alarms"
    worst = max(alarms, key=lambda a: abs(a["deviation_n"]))
    assert abs(worst["height_m"] - 1.25) <= 0.1, worst
    # a misaligned joint bends the rail over +-0.31 m (brackets): alarms stay within that span
    assert all(abs(a["height_m"] - 1.25) <= 0.4 for a in alarms), [a["height_m"] for a in alarms]
    assert all(not e["open_alarms"] for e in fleet if e["installation"]["name"].startswith("demo-bench-healthy"))
    assert {e["installation"]["name"] for e in fleet[-2:]} == {"demo-bench-healthy", "demo-bench-healthy-2"}

    # `liftmon upload`: a re-run of the same files is safe and says so
    iid = fleet[1]["installation"]["id"]
    f = tmp_path / "t.parquet"
    f.write_bytes(trip_bytes("parquet", trip_id="cli-1"))
    first = _cli(env, "upload", str(f), "--url", url, "--key", key, "--installation", str(iid))
    again = _cli(env, "upload", str(f), "--url", url, "--key", key, "--installation", str(iid))
    assert first.returncode == 0 and "accepted" in first.stdout, first.stderr
    assert again.returncode == 0 and "already stored" in again.stdout
    bad = tmp_path / "bad.csv"
    bad.write_bytes(trip_bytes("csv", trip_id="cli-2", drop=("alpha",)))
    r = _cli(env, "upload", str(bad), "--url", url, "--key", key, "--installation", str(iid))
    assert r.returncode == 1 and "channel alpha" in r.stderr

    # the cap on a real socket: a chunked body (no Content-Length) is answered 413 long before its end
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall((f"POST /api/v1/installations/{iid}/trips HTTP/1.1\r\nHost: x\r\nX-API-Key: {key}\r\n"
                   "Content-Type: text/csv\r\nTransfer-Encoding: chunked\r\n\r\n").encode())
        sent, chunk = 0, b"z" * 65536
        s.settimeout(0.05)
        answer = b""
        while sent < 50 * CAP and not answer:
            try:
                s.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                sent += len(chunk)
                answer = s.recv(4096)
            except socket.timeout:
                continue
            except (BrokenPipeError, ConnectionResetError):
                break
        s.settimeout(5)
        answer = answer or s.recv(4096)
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert sent < 4 * CAP, f"server read {sent} bytes before answering"

    # shutdown: SIGINT stops the API and its worker processes (test_lifecycle.py has the details)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(30) == 0
    assert not service_processes(proc.pid, f"LIFTMON_DATA_DIR={env['LIFTMON_DATA_DIR']}")


def test_upload_client_retries_then_succeeds(tmp_path):
    f = tmp_path / "t.json"
    f.write_bytes(b"{}")
    answers = iter([httpx.Response(503, headers={"Retry-After": "0"}), httpx.ConnectError("refused"),
                    httpx.Response(202, json={"trip_id": 1, "job_id": 2, "trip_uid": "x", "created": True})])

    def handler(request):
        a = next(answers)
        if isinstance(a, Exception):
            raise a
        assert request.headers["content-type"] == "application/json"
        return a

    with httpx.Client(transport=httpx.MockTransport(handler)) as c:
        status, body = upload_file(c, "http://x", 1, f, retries=3, backoff=0.01)
    assert status == 202 and body["job_id"] == 2
