"""Tenants and API keys.

A key reads ``lm_<key_id>_<secret>``: ``key_id`` (public, 12 hex) finds the row, and only the SHA-256 of
the 256-bit random secret is stored (a slow password hash buys nothing for secrets of that entropy).
The full key is returned once, by :func:`create_key`, and never logged.

Verified keys may be remembered in process by a :class:`KeyCache` for a short TTL
(``LIFTMON_API_KEY_CACHE_TTL_S``, default 5 s), so a device uploading many trips costs one lookup per TTL,
not one per request. Revoking a key therefore takes effect within that TTL in every API process. The
cache holds the SHA-256 of the presented key, never the key itself, and only keys that verified.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.errors import Invalid, NotFound
from app.models import ROLES, ApiKey, Installation, Tenant, utcnow

PREFIX = "lm"


@dataclass(frozen=True)
class Principal:
    """Who is calling: the tenant every query is scoped to, the role, and an optional device scope."""

    tenant_id: int
    role: str
    key_id: str
    installation_id: int | None = None

    def can_see_installation(self, installation_id: int) -> bool:
        return self.installation_id is None or self.installation_id == installation_id


def _hash(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def get_or_create_tenant(session: Session, name: str) -> Tenant:
    name = name.strip()
    if not name:
        raise Invalid("tenant name must not be empty")
    tenant = session.scalar(select(Tenant).where(Tenant.name == name))
    if tenant is None:
        tenant = Tenant(name=name)
        session.add(tenant)
        session.flush()
    return tenant


def create_key(session: Session, tenant: str, role: str, *, installation_id: int | None = None,
               label: str | None = None) -> tuple[ApiKey, str]:
    """Create an API key for ``tenant`` (created if new). Returns the row and the plaintext key,
    which is not stored anywhere."""
    if role not in ROLES:
        raise Invalid(f"role must be one of {', '.join(ROLES)}, not {role!r}")
    t = get_or_create_tenant(session, tenant)
    if installation_id is not None:
        inst = session.scalar(select(Installation).where(Installation.id == installation_id,
                                                         Installation.tenant_id == t.id))
        if inst is None:
            raise NotFound(f"installation {installation_id} not found in tenant {tenant!r}")
        if role != "uploader":
            raise Invalid("only uploader keys can be bound to one installation")
    key_id = secrets.token_hex(6)
    secret = secrets.token_urlsafe(32)
    row = ApiKey(tenant_id=t.id, key_id=key_id, secret_hash=_hash(secret), role=role,
                 installation_id=installation_id, label=label)
    session.add(row)
    session.flush()
    return row, f"{PREFIX}_{key_id}_{secret}"


def authenticate(session: Session, key: str) -> Principal | None:
    """The principal for a presented key, or None (unknown, malformed, revoked or wrong secret)."""
    parts = key.split("_", 2)
    if len(parts) != 3 or parts[0] != PREFIX:
        return None
    _, key_id, secret = parts
    row = session.execute(select(ApiKey.tenant_id, ApiKey.role, ApiKey.installation_id, ApiKey.secret_hash,
                                 ApiKey.revoked_at).where(ApiKey.key_id == key_id)).first()
    if row is None or row.revoked_at is not None:
        return None
    if not hmac.compare_digest(row.secret_hash, _hash(secret)):
        return None
    return Principal(tenant_id=row.tenant_id, role=row.role, key_id=key_id, installation_id=row.installation_id)


class TTLCache:
    """Values remembered for ``ttl_s`` seconds (thread-safe, at most ``max_entries``, the least
    recently stored dropped first). ``ttl_s == 0`` disables it."""

    def __init__(self, ttl_s: float, max_entries: int = 10_000, clock: Callable[[], float] = time.monotonic):
        self.ttl_s = ttl_s
        self.max_entries = max_entries
        self.clock = clock
        self._lock = threading.Lock()
        self._entries: OrderedDict[Any, tuple[float, Any]] = OrderedDict()

    def get(self, key: Any) -> Any | None:
        if self.ttl_s <= 0:
            return None
        with self._lock:
            hit = self._entries.get(key)
            if hit is None:
                return None
            if self.clock() >= hit[0]:
                del self._entries[key]
                return None
            return hit[1]

    def put(self, key: Any, value: Any) -> None:
        if self.ttl_s <= 0:
            return
        with self._lock:
            self._entries[key] = (self.clock() + self.ttl_s, value)
            self._entries.move_to_end(key)
            while len(self._entries) > self.max_entries:
                self._entries.popitem(last=False)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()


class KeyCache(TTLCache):
    """Keys verified in the last ``ttl_s`` seconds -> their :class:`Principal`.

    Entries are keyed by the SHA-256 of the whole presented key (:meth:`digest`); a failed
    verification is never stored (each one goes to the database), so random keys cannot fill it.
    """

    @staticmethod
    def digest(key: str) -> bytes:
        return hashlib.sha256(key.encode()).digest()


def revoke_key(session: Session, key_id: str) -> None:
    row = session.scalar(select(ApiKey).where(ApiKey.key_id == key_id))
    if row is None:
        raise NotFound(f"key {key_id} not found")
    row.revoked_at = utcnow()


class RateLimiter:
    """At most ``limit`` events per key in a window of ``window_s`` seconds (a fixed window that
    opens at the key's first event), thread-safe, in bounded memory: at most ``max_entries`` keys,
    the least recently used dropped first (so a flood of new keys costs a bounded table, and at
    worst forgets an old key's count).

    ``take`` counts an event and tells how long to wait when the key is over its limit (0 when it
    may go on); ``hit`` only counts, ``blocked_for`` only looks (for failures: count the failure,
    refuse the next attempt)."""

    def __init__(self, limit: int, window_s: float = 60.0, max_entries: int = 10_000,
                 clock: Callable[[], float] = time.monotonic):
        self.limit, self.window_s, self.max_entries, self.clock = limit, window_s, max_entries, clock
        self._lock = threading.Lock()
        self._entries: OrderedDict[Any, list[float]] = OrderedDict()

    def _entry(self, key: Any, now: float) -> list[float]:
        e = self._entries.get(key)
        if e is None or now >= e[0] + self.window_s:
            e = [now, 0.0]
            self._entries[key] = e
            while len(self._entries) > self.max_entries:
                self._entries.popitem(last=False)
        self._entries.move_to_end(key)
        return e

    def take(self, key: Any) -> float:
        with self._lock:
            now = self.clock()
            e = self._entry(key, now)
            if e[1] >= self.limit:
                return max(e[0] + self.window_s - now, 0.001)
            e[1] += 1
            return 0.0

    def hit(self, key: Any) -> None:
        with self._lock:
            self._entry(key, self.clock())[1] += 1

    def blocked_for(self, key: Any) -> float:
        with self._lock:
            e = self._entries.get(key)
            now = self.clock()
            if e is None or now >= e[0] + self.window_s or e[1] < self.limit:
                return 0.0
            return max(e[0] + self.window_s - now, 0.001)

    def __len__(self) -> int:
        return len(self._entries)
