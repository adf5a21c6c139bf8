"""The HTTP client of ``liftmon upload`` and the demo seeding: uploading trip files with retries.

Re-sending is safe: the server answers an identical re-upload with the same trip and job ids.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import httpx

CONTENT_TYPE = {".parquet": "application/vnd.apache.parquet", ".csv": "text/csv", ".json": "application/json"}
RETRY_STATUS = {429, 502, 503, 504}


def upload_file(client: httpx.Client, url: str, installation: int, path: Path, *, retries: int = 5,
                backoff: float = 0.5, params: dict | None = None) -> tuple[int, dict]:
    """POST one trip file; retries connection errors and 429/5xx with exponential backoff (honouring
    Retry-After). Returns (status, body); status 0 when no answer came."""
    ctype = CONTENT_TYPE.get(path.suffix.lower())
    if ctype is None:
        raise ValueError(f"{path}: unknown extension {path.suffix!r}; use .parquet, .csv or .json")
    data = path.read_bytes()
    endpoint = f"{url.rstrip('/')}/api/v1/installations/{installation}/trips"
    delay = backoff
    for attempt in range(retries + 1):
        try:
            r = client.post(endpoint, content=data, headers={"Content-Type": ctype}, params=params or {})
        except httpx.TransportError as exc:
            if attempt == retries:
                return 0, {"detail": f"{type(exc).__name__}: {exc}"}
        else:
            if r.status_code not in RETRY_STATUS or attempt == retries:
                try:
                    body = r.json()
                except ValueError:
                    body = {"detail": r.text[:500]}
                return r.status_code, body
            ra = r.headers.get("retry-after")
            if ra and ra.isdigit():
                delay = max(delay, float(ra))
        time.sleep(delay)
        delay = min(delay * 2, 30.0)
    return 0, {"detail": "unreachable"}  # pragma: no cover


def wait_until_ready(url: str, *, path: str = "/readyz", timeout_s: float = 60.0,
                     alive: Callable[[], bool] | None = None, interval_s: float = 0.2) -> bool:
    """Poll ``url + path`` until it answers 200: True then; False after ``timeout_s``, or as soon as
    ``alive()`` (e.g. "the server process still runs") is False. The one readiness wait of the CLI,
    the tests and the benchmarks."""
    deadline = time.monotonic() + timeout_s
    while alive is None or alive():
        try:
            if httpx.get(f"{url.rstrip('/')}{path}", timeout=2).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            return False
        time.sleep(interval_s)
    return False


@dataclass(frozen=True)
class UploadOutcome:
    """One file's upload: ``status`` 202 when stored (``created`` False: it already was), 0 when the
    file could not be sent or no answer came."""

    path: str
    status: int
    body: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == 202

    def describe(self) -> str:
        if self.ok:
            what = "accepted" if self.body.get("created") else "already stored"
            return (f"{self.path}: {what}: trip {self.body['trip_id']} ({self.body['trip_uid']}), "
                    f"job {self.body['job_id']}")
        lines = [f"{self.path}: failed ({self.status or 'no response'}): {self.body.get('detail')}"]
        lines += [f"    channel {p.get('channel')!s} row {p.get('row')!s}: {p.get('message')}"
                  for p in self.body.get("problems") or []]
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"path": self.path, "status": self.status, "ok": self.ok, **self.body}


def upload_paths(url: str, key: str, installation: int, paths: Iterable[str], *, retries: int = 5,
                 timeout: float = 60.0, on_done: Callable[[UploadOutcome], None] | None = None) -> list[UploadOutcome]:
    """Upload files one after the other with one client; ``on_done`` sees each outcome as it comes."""
    out = []
    with httpx.Client(headers={"Authorization": f"Bearer {key}"}, timeout=timeout) as client:
        for p in paths:
            path = Path(p)
            if not path.is_file():
                outcome = UploadOutcome(p, 0, {"detail": "no such file"})
            else:
                try:
                    outcome = UploadOutcome(p, *upload_file(client, url, installation, path, retries=retries))
                except ValueError as exc:
                    outcome = UploadOutcome(p, 0, {"detail": str(exc)})
            out.append(outcome)
            if on_done:
                on_done(outcome)
    return out
