"""Tenants and API keys.

A key reads ``lm_<key_id>_<secret>``: ``key_id`` (public, 12 hex) finds the row, and only the SHA-256 of
the 256-bit random secret is stored (a slow password hash buys nothing for secrets of that entropy).
The full key is returned once, by :func:`create_key`, and never logged.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.errors import Invalid, NotFound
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
    row = session.scalar(select(ApiKey).where(ApiKey.key_id == key_id))
    if row is None or row.revoked_at is not None:
        return None
    if not hmac.compare_digest(row.secret_hash, _hash(secret)):
        return None
    return Principal(tenant_id=row.tenant_id, role=row.role, key_id=row.key_id, installation_id=row.installation_id)


def revoke_key(session: Session, key_id: str) -> None:
    row = session.scalar(select(ApiKey).where(ApiKey.key_id == key_id))
    if row is None:
        raise NotFound(f"key {key_id} not found")
    row.revoked_at = utcnow()
