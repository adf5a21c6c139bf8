"""Browser sessions: sign in with an API key once, then an HttpOnly, SameSite=Strict cookie.

The cookie holds a short-lived token the server signs (HMAC-SHA256): the key's public id, tenant,
role, device scope, expiry and a random nonce -- never the key. Every request re-checks that the
key is still valid (a revoked key ends its sessions within ``api_key_cache_ttl_s``), and resolves to
the same :class:`~app.services.tenants.Principal` as an API key does, so the services' tenant and
role checks apply unchanged.

State-changing browser requests need a CSRF token derived from the session (HMAC of its nonce; sent
as the form field ``csrf`` or the header ``X-CSRF-Token``) and, when the browser sends one, an
``Origin`` equal to the service's own.

The signing secret is ``LIFTMON_SESSION_SECRET`` or, without it, a random one kept in
``<data_dir>/session.key`` (mode 0600), shared by every API process on that data directory.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import os
import secrets
import time
from dataclasses import dataclass
from pathlib import Path

from fastapi import Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import select

from app.core.errors import Forbidden, ServiceError
from app.models import ApiKey
from app.services.tenants import Principal, TTLCache, authenticate

COOKIE = "liftmon_session"
SESSION_TTL_S = 3600  # one hour, renewed while the browser is used (see :func:`refresh_cookie`)
RENEW_BELOW_S = SESSION_TTL_S / 2


class LoginRequired(ServiceError):
    status_code = 401


class CsrfFailed(Forbidden):
    pass


def load_secret(data_dir: Path, configured: str | None = None) -> bytes:
    """The session-signing key: ``LIFTMON_SESSION_SECRET`` (Settings.session_secret) when set, else a
    random one created once in the data directory."""
    if configured:
        return hashlib.sha256(configured.encode()).digest()
    path = data_dir / "session.key"
    try:
        return bytes.fromhex(path.read_text().strip())
    except FileNotFoundError:
        pass
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(secrets.token_hex(32))
    try:
        os.link(tmp, path)  # first writer wins; a concurrent process reads the winner's secret
    except FileExistsError:
        pass
    finally:
        tmp.unlink(missing_ok=True)
    return bytes.fromhex(path.read_text().strip())


def _b64(b: bytes) -> str:
    return base64.urlsafe_b64encode(b).decode().rstrip("=")


def _unb64(s: str) -> bytes:
    return base64.urlsafe_b64decode(s + "=" * (-len(s) % 4))


@dataclass(frozen=True)
class WebSession:
    principal: Principal
    tenant_name: str
    expires: int
    nonce: str
    csrf: str


class Sessions:
    """Issues and verifies session tokens; remembers for ``ttl_s`` which key ids are still valid."""

    def __init__(self, secret: bytes, key_ttl_s: float):
        self.secret = secret
        self.valid_keys = TTLCache(key_ttl_s)

    def _sign(self, payload: bytes) -> str:
        return _b64(hmac.new(self.secret, payload, hashlib.sha256).digest())

    def issue(self, who: Principal, tenant_name: str, now: float | None = None) -> str:
        now = time.time() if now is None else now
        body = json.dumps({"t": who.tenant_id, "tn": tenant_name, "r": who.role, "k": who.key_id,
                           "i": who.installation_id,
                           "e": int(now + SESSION_TTL_S), "n": secrets.token_hex(8)},
                          separators=(",", ":")).encode()
        return f"{_b64(body)}.{self._sign(body)}"

    def verify(self, token: str, now: float | None = None) -> WebSession | None:
        """The session of a token this server signed and that has not expired, else None."""
        try:
            body_s, sig = token.split(".", 1)
            body = _unb64(body_s)
        except (ValueError, TypeError):
            return None
        if not hmac.compare_digest(sig, self._sign(body)):
            return None
        try:
            d = json.loads(body)
            who = Principal(tenant_id=int(d["t"]), role=str(d["r"]), key_id=str(d["k"]),
                            installation_id=None if d["i"] is None else int(d["i"]))
            expires, nonce, tenant_name = int(d["e"]), str(d["n"]), str(d["tn"])
        except (ValueError, KeyError, TypeError):
            return None
        if (time.time() if now is None else now) >= expires:
            return None
        return WebSession(who, tenant_name, expires, nonce, self.csrf_for(nonce))

    def csrf_for(self, nonce: str) -> str:
        return self._sign(b"csrf:" + nonce.encode())


def sessions_of(request: Request) -> Sessions:
    """The app's :class:`Sessions`, built on first use (reading or creating the secret)."""
    sess = getattr(request.app.state, "liftmon_web", None)
    if sess is None:
        st = request.app.state.liftmon
        configured = st.settings.session_secret.get_secret_value() if st.settings.session_secret else None
        sess = request.app.state.liftmon_web = Sessions(load_secret(st.settings.data_dir, configured),
                                                        st.settings.api_key_cache_ttl_s)
    return sess


async def login(request: Request, key: str) -> tuple[Principal, str] | None:
    """The principal of an API key and its tenant's name, looked up in the database."""
    from app.models import Tenant

    st = request.app.state.liftmon

    def lookup():
        with st.sessions() as s:
            who = authenticate(s, key)
            if who is None:
                return None
            return who, s.scalar(select(Tenant.name).where(Tenant.id == who.tenant_id))

    return await run_in_threadpool(lookup)


async def _key_still_valid(request: Request, who: Principal) -> bool:
    sess = sessions_of(request)
    if sess.valid_keys.get(who.key_id):
        return True
    st = request.app.state.liftmon

    def lookup():
        with st.sessions() as s:
            row = s.execute(select(ApiKey.tenant_id, ApiKey.role, ApiKey.installation_id, ApiKey.revoked_at)
                            .where(ApiKey.key_id == who.key_id)).first()
        return (row is not None and row.revoked_at is None and row.tenant_id == who.tenant_id
                and row.role == who.role and row.installation_id == who.installation_id)

    ok = await run_in_threadpool(lookup)
    if ok:
        sess.valid_keys.put(who.key_id, True)
    return ok


async def current_session(request: Request) -> WebSession | None:
    """The request's valid session, or None (no cookie, bad signature, expired, key revoked)."""
    token = request.cookies.get(COOKIE)
    if not token:
        return None
    ws = sessions_of(request).verify(token)
    if ws is None or not await _key_still_valid(request, ws.principal):
        return None
    request.state.web_session = ws
    return ws


async def web_session(request: Request) -> WebSession:
    ws = await current_session(request)
    if ws is None:
        raise LoginRequired("sign in with your API key to see this page")
    return ws


def check_origin(request: Request) -> None:
    """Reject a cross-site request: an Origin (or, without it, a Referer) of another host."""
    origin = request.headers.get("origin") or request.headers.get("referer")
    if not origin:
        return  # same-origin form posts from older browsers; the CSRF token still has to match
    own = f"{request.url.scheme}://{request.headers.get('host', request.url.netloc)}"
    if origin != own and not origin.startswith(own + "/"):
        raise CsrfFailed("cross-site request refused: it does not come from this dashboard")


def check_csrf(request: Request, ws: WebSession, submitted: str | None) -> None:
    check_origin(request)
    token = submitted or request.headers.get("x-csrf-token")
    if not token or not hmac.compare_digest(token, ws.csrf):
        raise CsrfFailed("the form's security token is missing or stale: reload the page and try again")


def set_cookie(response, request: Request, token: str) -> None:
    response.set_cookie(COOKIE, token, max_age=SESSION_TTL_S, httponly=True, samesite="strict",
                        secure=request.url.scheme == "https", path="/")


def refresh_cookie(response, request: Request, ws: WebSession) -> None:
    """Renew a session in use once less than half its lifetime is left."""
    if ws.expires - time.time() < RENEW_BELOW_S:
        set_cookie(response, request, sessions_of(request).issue(ws.principal, ws.tenant_name))


def clear_cookie(response) -> None:
    response.delete_cookie(COOKIE, path="/", httponly=True, samesite="strict")
