"""The webhook deliverer: a thread in each worker process that sends due deliveries of the outbox
(:mod:`app.services.notifications`). Any number may run: deliveries are claimed with a lease."""

from __future__ import annotations

import logging
import threading

from sqlalchemy.orm import Session, sessionmaker

from app.core.settings import Settings
from app.services.notifications import DeliveryPolicy, deliver_due

log = logging.getLogger(__name__)


class DelivererThread(threading.Thread):
    def __init__(self, sessions: sessionmaker[Session], settings: Settings):
        super().__init__(daemon=True, name="webhook-deliverer")
        self.sessions, self.settings = sessions, settings
        self.policy = DeliveryPolicy.from_settings(settings)
        self.stop = threading.Event()

    def run(self) -> None:
        import httpx

        with httpx.Client(follow_redirects=False) as client:
            while not self.stop.is_set():
                try:
                    deliver_due(self.sessions, client, self.policy)
                except Exception:  # database down: next round
                    log.warning("webhook delivery round failed", exc_info=True)
                self.stop.wait(self.settings.webhook_poll_interval_s)
