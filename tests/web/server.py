"""A real liftmon service for browser tests and screenshots: uvicorn on a free 127.0.0.1 port in a
thread, and a worker thread draining the job queue (the real analysis), on one SQLite data dir."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import httpx
import uvicorn

from app.core.db import make_engine, make_sessionmaker, migrate, session_scope
from app.core.settings import Settings
from app.dispatch import Queue
from app.jobs import runner
from app.main import create_app
from app.services.tenants import create_key


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveService:
    def __init__(self, data_dir: Path, **settings):
        self.settings = Settings(data_dir=data_dir, workers=0, api_key_cache_ttl_s=0.5, **settings)
        migrate(self.settings.effective_database_url)
        self.engine = make_engine(self.settings)
        self.sessions = make_sessionmaker(self.engine)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._stop = threading.Event()

    def key(self, tenant: str, role: str, installation_id: int | None = None) -> str:
        with session_scope(self.sessions) as s:
            return create_key(s, tenant, role, installation_id=installation_id)[1]

    def start(self) -> "LiveService":
        app = create_app(self.settings)
        cfg = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on")
        self.server = uvicorn.Server(cfg)
        self._api = threading.Thread(target=self.server.run, daemon=True, name="api")
        self._api.start()
        self.queue = Queue(self.settings)
        self.queue.context = runner.JobContext.create(self.settings)
        self._worker = threading.Thread(target=self._drain, daemon=True, name="worker")
        self._worker.start()
        for _ in range(200):
            try:
                if httpx.get(self.url + "/healthz", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.05)
        raise RuntimeError("the live service did not start")

    def _drain(self) -> None:
        while not self._stop.is_set():
            try:
                if not self.queue.drain(max_tasks=1):
                    time.sleep(0.1)
            except Exception:  # noqa: BLE001 - a failing job is recorded on its row; keep draining
                time.sleep(0.1)

    def wait_jobs(self, timeout_s: float = 300) -> None:
        """Until no job is queued or running."""
        from sqlalchemy import func, select

        from app.models import Job

        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            with self.sessions() as s:
                n = s.scalar(select(func.count()).select_from(Job).where(Job.status.in_(("queued", "running"))))
            if not n:
                return
            time.sleep(0.2)
        raise TimeoutError("jobs still pending")

    def stop(self) -> None:
        self._stop.set()
        self.server.should_exit = True
        self._api.join(10)
        self._worker.join(10)
        self.queue.context.engine.dispose()
        self.queue.close()
        self.engine.dispose()
