"""The dashboard's pages: server-rendered HTML (Jinja2, ``frontend/templates``), one bookmarkable URL
each, over the same services as the API and scoped by the same Principal.

Errors on pages are shown in words on an error page with the right status (a stack trace never
reaches the browser); a page asked for without a session redirects to the sign-in page and back.
"""

from __future__ import annotations

import datetime as dt
import gzip
import json
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, TypeVar
from urllib.parse import parse_qs, quote, urlencode

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from fastapi.routing import APIRoute
from fastapi.templating import Jinja2Templates
from pydantic import ValidationError
from sqlalchemy import select

from app import schemas
from app.auth.session import (
    LoginRequired,
    WebSession,
    check_csrf,
    check_origin,
    clear_cookie,
    current_session,
    login,
    refresh_cookie,
    sessions_of,
    set_cookie,
    web_session,
)
from app.core.errors import Forbidden, Invalid, NotFound, ServiceError
from app.dispatch import dispatch
from app.models import Alarm, Installation, Job
from app.services import alarms as alarm_service
from app.services import (
    baselines,
    dashboard,
    installations,
    lift_types,
    maintenance,
    parameters,
    retention,
    studies,
    trips,
    twin_fmus,
    twins,
)
from app.web import FRONTEND, figures
from liftcore.monitoring import coverage
from liftcore.physics.params import preset_names

if TYPE_CHECKING:
    from liftcore.trip.codecs import Format

log = logging.getLogger(__name__)

templates = Jinja2Templates(directory=str(FRONTEND / "templates"))
CSP = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; "
       "font-src 'self' data:; connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'")
PAGE_SIZES = (25, 50, 100)
VIEW_ROLES = ("viewer", "operator", "admin")


def _fmt_n(v: float | None, digits: int = 1) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.{digits}f} N"


def _iso(t: dt.datetime | None) -> str:
    return "" if t is None else t.astimezone(dt.timezone.utc).isoformat().replace("+00:00", "Z")


def _utc_text(t: dt.datetime | None) -> str:
    return "" if t is None else t.astimezone(dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def _filesize(n: int) -> str:
    size = float(n)
    for unit in ("bytes", "kB", "MB", "GB", "TB"):
        if size < 1000 or unit == "TB":
            return f"{size:,.0f} {unit}" if unit == "bytes" else f"{size:,.1f} {unit}"
        size /= 1000
    return f"{n} bytes"  # pragma: no cover - the loop returns


templates.env.filters["filesize"] = _filesize
templates.env.filters["newtons"] = _fmt_n
templates.env.filters["motion"] = lambda name: coverage.MOTION_LABELS.get(name, name)
templates.env.filters["iso"] = _iso
templates.env.filters["utc"] = _utc_text
templates.env.globals["quote"] = quote


def alarm_ranges(alarms) -> list[dict[str, Any]]:
    """Active alarms of one installation merged per direction into runs of adjacent height bins (a
    misaligned joint bends the rail over +-the bracket span, so it raises several neighbouring
    bins): the run's span, its peak (the bin of largest |deviation|) and whether any is still open."""
    runs: list[dict[str, Any]] = []
    rank = {"open": 0, "acknowledged": 1, "resolved": 2}
    for a in sorted(alarms, key=lambda a: (a.status == "resolved", a.direction != "up", a.bin_index)):
        r = runs[-1] if runs else None
        if (r is None or r["direction"] != a.direction or a.bin_index > r["last_bin"] + 1
                or (r["status"] == "resolved") != (a.status == "resolved")):
            r = {"direction": a.direction, "lo": a.height_lo_m, "hi": a.height_hi_m, "n": 0, "open": False,
                 "peak": a.height_m, "peak_dev": abs(a.deviation_n), "last_bin": a.bin_index, "messages": [],
                 "ids": [], "status": a.status, "raised_at": a.raised_at}
            runs.append(r)
        r["hi"], r["last_bin"], r["n"] = a.height_hi_m, a.bin_index, r["n"] + 1
        r["open"] |= a.status == "open"
        r["ids"].append(a.id)
        r["messages"].append(a.message)
        if rank[a.status] < rank[r["status"]]:
            r["status"] = a.status
        r["raised_at"] = min(r["raised_at"], a.raised_at)
        if abs(a.deviation_n) > r["peak_dev"]:
            r["peak"], r["peak_dev"] = a.height_m, abs(a.deviation_n)
        if a.height_basis == "rail" and (r.get("forecast") is None or (a.due_at is not None and (
                r["forecast"].due_at is None or a.due_at < r["forecast"].due_at))):
            r["forecast"] = a  # the run's size and due date: its defect due first
    return runs


def _safe_next(target: str | None, default: str = "/") -> str:
    """Only same-site paths (no scheme, no host, no '//' or backslash tricks)."""
    if not target or not target.startswith("/") or target.startswith("//") or "\\" in target:
        return default
    return target


class PageRoute(APIRoute):
    """Service errors become HTML error pages; a missing session redirects to the sign-in page."""

    def get_route_handler(self) -> Callable:
        handler = super().get_route_handler()

        async def route(request: Request) -> Response:
            try:
                return await handler(request)
            except LoginRequired:
                if request.method == "GET":
                    nxt = request.url.path + (f"?{request.url.query}" if request.url.query else "")
                    return RedirectResponse(f"/login?next={quote(nxt)}", status_code=303)
                return _error_page(request, 401, "Your session has ended: sign in again, then repeat the action.")
            except ServiceError as exc:
                return _error_page(request, exc.status_code, exc.message)
            except ValidationError as exc:
                return _error_page(request, 422, "; ".join(e["msg"] for e in exc.errors()))
            except Exception:  # noqa: BLE001 - the page says so in words; the log has the trace
                log.exception("dashboard page %s failed", request.url.path)
                return _error_page(request, 500, "Something went wrong on the server while building this page. "
                                                 "It has been logged; try again, or tell your administrator.")

        return route


router = APIRouter(route_class=PageRoute, include_in_schema=False)
#: the browser's JSON calls (upload, job status): errors as the API gives them (detail, problems)
json_router = APIRouter(include_in_schema=False)


def render(request: Request, template_name: str, ws: WebSession | None, status: int = 200, **ctx: Any) -> HTMLResponse:
    resp = templates.TemplateResponse(request, template_name, {"ws": ws, "who": ws.principal if ws else None,
                                                      "path": request.url.path, **ctx}, status_code=status)
    resp.headers["Content-Security-Policy"] = CSP
    resp.headers["X-Content-Type-Options"] = "nosniff"
    resp.headers["Referrer-Policy"] = "same-origin"
    resp.headers["Cache-Control"] = "no-store"
    if ws is not None:
        refresh_cookie(resp, request, ws)
    return gzip_if_accepted(request, resp)


_R = TypeVar("_R", bound=Response)


def gzip_if_accepted(request: Request, resp: _R) -> _R:
    """Pages carry their plot data inline (a 5,000-trip heatmap is ~1 MB of JSON, ~150 kB gzipped)."""
    if len(resp.body) > 4096 and "gzip" in request.headers.get("accept-encoding", ""):
        resp.body = gzip.compress(resp.body, compresslevel=5)
        resp.headers["Content-Encoding"] = "gzip"
        resp.headers["Content-Length"] = str(len(resp.body))
        resp.headers["Vary"] = "Accept-Encoding"
    return resp


TITLES = {400: "Bad request", 401: "Please sign in", 403: "Not allowed", 404: "Not found", 409: "Conflict",
          413: "Too large", 415: "Unsupported format", 422: "Not accepted", 500: "Server error",
          503: "Service unavailable"}


def _error_page(request: Request, status: int, message: str) -> HTMLResponse:
    ws = getattr(request.state, "web_session", None)
    return render(request, "error.html", ws, status=status, title=TITLES.get(status, "Error"), message=message)


def _need(ws: WebSession, roles=VIEW_ROLES) -> None:
    if ws.principal.role not in roles:
        raise Forbidden(f"this needs the role {' or '.join(roles)}; you are signed in as {ws.principal.role}")


async def _form(request: Request) -> dict[str, list[str]]:
    body = (await request.body()).decode("utf-8", "replace")
    return parse_qs(body, keep_blank_values=True)


async def _checked_form(request: Request, roles: tuple[str, ...]) -> tuple[WebSession, dict[str, list[str]]]:
    """A state-changing form post: the session, its CSRF token, then the role (in that order, so a
    forged post is refused before anything says what the role may do)."""
    ws = await web_session(request)
    form = await _form(request)
    check_csrf(request, ws, _one(form, "csrf"))
    _need(ws, roles)
    return ws, form


def _one(form: dict[str, list[str]], name: str, default: str = "") -> str:
    return (form.get(name) or [default])[0]


def _db(request: Request):
    return request.app.state.liftmon.sessions()


# -- sign-in --------------------------------------------------------------------------------------

@router.get("/login")
async def login_page(request: Request, next: str = "/"):
    ws = await current_session(request)
    if ws is not None:
        return RedirectResponse(_safe_next(next), status_code=303)
    return render(request, "login.html", None, next=_safe_next(next))


@router.post("/login")
async def login_submit(request: Request):
    check_origin(request)
    form = await _form(request)
    key, nxt = _one(form, "key").strip(), _safe_next(_one(form, "next", "/"))
    found = await login(request, key) if key else None
    if found is None:
        msg = "Enter your API key." if not key else "That key is not valid (unknown, mistyped or revoked)."
        return render(request, "login.html", None, status=401, next=nxt, error=msg)
    who, tenant_name = found
    if who.role == "uploader" and nxt == "/":
        nxt = "/upload"
    resp = RedirectResponse(nxt, status_code=303)
    set_cookie(resp, request, sessions_of(request).issue(who, tenant_name))
    return resp


@router.post("/logout")
async def logout(request: Request):
    ws = await current_session(request)
    if ws is not None:
        check_csrf(request, ws, _one(await _form(request), "csrf"))
    resp = RedirectResponse("/login", status_code=303)
    clear_cookie(resp)
    return resp


# -- fleet ----------------------------------------------------------------------------------------

@router.get("/")
async def fleet_page(request: Request, name: str = "", preset: str = "", alarm: str = "any", cursor: str = "",
                     limit: int = 50, start: int = 1, sort: str = "condition"):
    ws = await web_session(request)
    if ws.principal.role == "uploader":
        return RedirectResponse("/upload", status_code=303)
    _need(ws)
    limit = limit if limit in PAGE_SIZES else 50
    if alarm not in dashboard.ALARM_FILTERS:
        raise Invalid(f"the alarm filter must be one of {', '.join(dashboard.ALARM_FILTERS)}")
    if sort not in dashboard.SORTS:
        raise Invalid(f"the sort must be one of {', '.join(dashboard.SORTS)}")
    name = name.strip()[:200]

    def load():
        with _db(request) as s:
            rows, nxt, total = dashboard.fleet_page(s, ws.principal, name=name or None, preset=preset or None,
                                                    alarm=alarm, limit=limit, cursor=cursor or None, sort=sort)
            types = [{"id": t.id, "name": t.name} for t in lift_types.list_(s, ws.principal)]
            usage = retention.usage(s, ws.principal.tenant_id, request.app.state.liftmon.settings)
            return rows, nxt, total, dashboard.presets(s, ws.principal), types, usage

    rows, nxt, total, presets, types, usage = await run_in_threadpool(load)
    filters = {"name": name, "preset": preset, "alarm": alarm, "limit": limit, "sort": sort}
    base = {k: v for k, v in filters.items() if v not in ("", "any", 50, "condition")}
    next_url = "/?" + urlencode({**base, "cursor": nxt, "start": start + len(rows)}) if nxt else None
    first_url = "/?" + urlencode(base) if cursor else None
    for r in rows:
        r.spark_svg = figures.sparkline_svg(r.spark or [], r.threshold_n)
        r.alarm_runs = alarm_ranges(r.alarms or [])
        r.worst_defect = _worst_defect(r.alarms or [])
    return render(request, "fleet.html", ws, rows=rows, total=total, filters=filters, presets=presets,
                  next_url=next_url, first_url=first_url, start=start, page_sizes=PAGE_SIZES,
                  filtered=bool(base.keys() - {"limit", "sort"}), alarm_filters=dashboard.ALARM_FILTERS,
                  lift_types=types, preset_choices=preset_names(), storage=usage)


def _worst_defect(alarms: list[Alarm]) -> Alarm | None:
    """The active rail defect a planner looks at first: the one due first, else the largest."""
    rail = [a for a in alarms if a.height_basis == "rail"]
    if not rail:
        return None
    far = dt.datetime.max.replace(tzinfo=dt.timezone.utc)
    return min(rail, key=lambda a: (a.due_at or far, -(a.misalignment_mm or 0.0), -abs(a.deviation_n)))


@router.post("/installations/new")
async def create_installation(request: Request):
    ws, form = await _checked_form(request, ("admin",))
    # "kind" is "preset:NAME" or "type:ID" (one of the tenant's lift types); "preset" is the older form's field
    kind, _, value = _one(form, "kind", "preset:" + _one(form, "preset", "test-bench")).partition(":")
    try:
        if kind == "type":
            if not value.isdigit():
                raise Invalid(f"the installation was not created: lift type {value!r} is not a lift type's id")
            body = schemas.InstallationCreate(name=_one(form, "name").strip(), lift_type=int(value))
        else:
            body = schemas.InstallationCreate(name=_one(form, "name").strip(), preset=value)
    except ValidationError as exc:
        raise Invalid("the installation was not created: " + "; ".join(
            f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())) from None

    def create():
        with _db(request) as s:
            inst = installations.create(s, ws.principal, body)
            s.commit()
            return inst.id

    iid = await run_in_threadpool(create)
    return RedirectResponse(f"/installations/{iid}", status_code=303)


# -- installation ---------------------------------------------------------------------------------

def _joints(inst: Installation) -> list[float]:
    try:
        lp = parameters.lift_params(inst.preset, inst.overrides)
        return [float(j) for j in lp.cabin_rails.joints]
    except Exception:  # noqa: BLE001 - a preset without rail geometry: no marks
        return []


def _config_values(inst: Installation) -> dict[str, Any]:
    a, e = inst.alarm_config, inst.estimator
    return {"name": inst.name, "preset": inst.preset, "twin_version": str(inst.twin_version),
            "estimator.model": e.get("model", "x5np"), "estimator.sensors": e.get("sensors", "y6"),
            "estimator.cw_friction": e.get("cw_friction", "twin"),
            "estimator.load_level": e.get("load_level", "auto"),
            "alarms.mode": a.get("mode", "baseline"),
            "alarms.threshold_n": a.get("threshold_n"), "alarms.k": a.get("k"), "alarms.n": a.get("n"),
            "alarms.cusum_slack_n": a.get("cusum_slack_n"), "alarms.cusum_limit_n": a.get("cusum_limit_n"),
            "alarms.maintenance_limit_mm": a.get("maintenance_limit_mm", schemas.AlarmConfig().maintenance_limit_mm)}


CONFIG_CHOICES = {"preset": tuple(preset_names()), "estimator.model": schemas.MODELS,
                  "estimator.sensors": schemas.SENSOR_SETS, "estimator.cw_friction": ("twin", "estimated", "zero"),
                  "estimator.load_level": ("auto", "project", "keep"), "alarms.mode": ("baseline", "absolute")}


def _installation_context(request: Request, ws: WebSession, installation_id: int) -> dict[str, Any]:
    with _db(request) as s:
        inst = installations.get(s, ws.principal, installation_id)
        kpis = dashboard.kpi_series(s, inst.id)
        maps = dashboard.deviation_heatmap(s, inst.id)
        act = list(s.scalars(select(Alarm).where(Alarm.installation_id == inst.id, Alarm.tenant_id == ws.principal.tenant_id)
                             .order_by((Alarm.status == "resolved"), Alarm.raised_at.desc(), Alarm.id.desc()).limit(50)))
        recent = dashboard.recent_trips(s, inst.id)
        events = twins.events(s, ws.principal, inst)
        active_twin = next((tv for tv in twins.list_(s, inst) if tv.version == inst.twin_version), None)
        learning = baselines.learning_status(s, [inst])[inst.id]
        fmu_checks = [{"id": j.id, "status": j.status, "created_at": j.created_at, "error": j.error,
                       **{k: (j.progress or {}).get(k) for k in ("stage", "verdict", "version", "reasons")}}
                      for j in twin_fmus.checks(s, ws.principal, inst.id)[:5]]
        growth = [g for a in act if a.status in ("open", "acknowledged") and a.height_basis == "rail"
                  for g in [maintenance.growth_curve(s, inst, a)] if g is not None]
        actions = maintenance.list_actions(s, ws.principal, inst.id, limit=20)
    joints = _joints(inst)
    thr = float(inst.alarm_config.get("threshold_n") or 0) or None
    figs = {}
    if kpis:
        figs["history"] = figures.history(kpis, thr, "KPI history: friction deviation per trip", events)
    if maps:
        figs["heatmap"] = figures.heatmap(maps, joints, "Friction deviation by height and trip time")
    if growth:
        figs["growth"] = figures.defect_growth(growth, "Defect size per trip and its forecast")
    return {"inst": inst, "kpis": kpis, "maps": maps, "alarms": act, "alarm_runs": alarm_ranges(act),
            "recent": recent, "joints": joints, "active_twin": active_twin, "learning": learning,
            "fmu_checks": fmu_checks, "actions": actions, "kinds": MAINTENANCE_KINDS,
            "twin_events": [e for e in events if e["kind"] != "created" or e["source"] != "preset"],
            "figs": figs, "config": _config_values(inst), "choices": CONFIG_CHOICES, "errors": {}}


MAINTENANCE_KINDS = {"realign": "realigned a rail joint", "lubricate": "lubricated the rails",
                     "replace_liners": "replaced the shoe liners"}


@router.post("/installations/{installation_id}/maintenance")
async def record_maintenance(request: Request, installation_id: int):
    """A technician's maintenance action from the installation page (operator or admin), through the
    API's schema and service; the trips after it verify it."""
    ws, form = await _checked_form(request, ("admin", "operator"))
    height = _one(form, "height_m").strip()
    body = {"kind": _one(form, "kind"), "rail": _one(form, "rail") or None, "note": _one(form, "note").strip() or None,
            "height_m": _num(height) if height else None}
    try:
        parsed = schemas.MaintenanceActionCreate.model_validate(body)
    except ValidationError as exc:
        raise Invalid("; ".join(f"{'.'.join(str(x) for x in e['loc']) or 'form'}: "
                                f"{e['msg'].removeprefix('Value error, ')}" for e in exc.errors())) from None

    def apply():
        with _db(request) as s:
            action = maintenance.record_action(s, ws.principal, installation_id, parsed)
            s.commit()
            return action

    action = await run_in_threadpool(apply)
    what = "being verified by the next trips" if action.status == "verifying" else "recorded"
    return RedirectResponse(f"/installations/{installation_id}?done={quote(f'maintenance action {action.id} {what}')}"
                            "#maintenance-h", status_code=303)


@router.get("/installations/{installation_id}")
async def installation_page(request: Request, installation_id: int):
    ws = await web_session(request)
    _need(ws)
    ctx = await run_in_threadpool(_installation_context, request, ws, installation_id)
    return render(request, "installation.html", ws, done=request.query_params.get("done"), **ctx)


def _num(v: str) -> float | int | str | None:
    v = v.strip()
    if v == "":
        return None
    try:
        f = float(v)
    except ValueError:
        return v  # pydantic names the field and says it is not a number
    return int(f) if f.is_integer() and "." not in v and "e" not in v.lower() else f


@router.post("/installations/{installation_id}/config")
async def update_config(request: Request, installation_id: int):
    """Apply the configuration form through the API's schema and service; their messages are shown
    next to the fields they concern."""
    ws, form = await _checked_form(request, ("admin",))
    submitted = {k: _one(form, k) for k in _config_values(Installation(alarm_config={}, estimator={}))}
    body: dict[str, Any] = {
        "name": submitted["name"].strip(), "preset": submitted["preset"],
        "twin_version": submitted["twin_version"].strip(),
        "estimator": {"model": submitted["estimator.model"], "sensors": submitted["estimator.sensors"],
                      "cw_friction": submitted["estimator.cw_friction"],
                      "load_level": submitted["estimator.load_level"]},
        "alarms": {k.split(".", 1)[1]: _num(submitted[k]) for k in submitted if k.startswith("alarms.")}}

    def stored_alarms() -> dict[str, Any]:
        with _db(request) as s:
            return dict(installations.get(s, ws.principal, installation_id).alarm_config or {})

    # the form shows only part of the rule (the baseline's constants are set through the API): what it
    # does not show, or leaves empty, stays as stored instead of falling back to the schema's defaults
    body["alarms"] = {**await run_in_threadpool(stored_alarms),
                      **{k: v for k, v in body["alarms"].items() if v is not None}}
    errors: dict[str, str] = {}
    try:
        upd = schemas.InstallationUpdate.model_validate(body)
    except ValidationError as exc:
        upd = None
        for e in exc.errors():
            loc = [str(x) for x in e["loc"]]
            field = ".".join(loc) if loc else "form"
            msg = e["msg"].removeprefix("Value error, ")
            errors[field if field in submitted else (loc[0] if loc else "form")] = msg

    def apply():
        with _db(request) as s:
            maintenance.update_installation(s, ws.principal, installation_id, upd)
            s.commit()

    if upd is not None:
        try:
            await run_in_threadpool(apply)
            return RedirectResponse(f"/installations/{installation_id}?saved=1#configuration", status_code=303)
        except Invalid as exc:
            for p in exc.problems or [{"channel": "form", "message": exc.message}]:
                errors[p.get("channel") or "form"] = p["message"]
            if not exc.problems:
                errors["form"] = exc.message
        except ServiceError as exc:  # e.g. Conflict on the name
            errors["name" if exc.status_code == 409 else "form"] = exc.message
    ctx = await run_in_threadpool(_installation_context, request, ws, installation_id)
    ctx["config"] = submitted
    ctx["errors"] = errors
    return render(request, "installation.html", ws, status=422, **ctx)


# -- trip -----------------------------------------------------------------------------------------

@router.get("/installations/{installation_id}/trips/{trip_id}")
async def trip_page(request: Request, installation_id: int, trip_id: int):
    ws = await web_session(request)
    _need(ws)

    def load():
        with _db(request) as s:
            inst = installations.get(s, ws.principal, installation_id)
            trip = trips.get_trip(s, ws.principal, installation_id, trip_id)
            return inst, trip, trips.trip_details(s, trip)

    inst, trip, d = await run_in_threadpool(load)
    figs = {}
    car = [p for p in d.profiles if p.height_basis == "car"]  # Figure 7 is friction on the car's height
    if car:
        figs["friction"] = figures.trip_friction(car, _joints(inst),
                                                 f"Cabin friction vs height: trip {trip.trip_uid}")
    if d.signals:
        figs["signals"] = figures.trip_signals(d.signals)
    has_commissioning = any(p.measured is not None for p in car)
    coverage = {p.direction: (p.meta or {}).get("coverage", {}).get(p.direction) for p in car}
    # the trip's own defects on the rail (its deviation from the twin, this trip alone: what the alarms
    # judge over many trips), lowest first
    defects = sorted(({**dfc, "direction": p.direction} for p in d.profiles if p.height_basis == "rail"
                      for dfc in (p.defects or [])), key=lambda x: (x.get("height", 0.0), x["direction"]))
    return render(request, "trip.html", ws, inst=inst, trip=trip, job=d.job, kpis=d.kpis, coverage=coverage,
                  profiles=car, figs=figs, has_commissioning=has_commissioning, signals=d.signals,
                  signal_labels=figures.SIGNAL_LABELS, defects=defects)


@json_router.get("/installations/{installation_id}/trips/{trip_id}/status.json")
async def trip_status(request: Request, installation_id: int, trip_id: int):
    """The trip's job status, polled by the trip page until the job has finished."""
    ws = await current_session(request)
    if ws is None or ws.principal.role not in VIEW_ROLES + ("uploader",):
        return JSONResponse({"detail": "sign in first"}, status_code=401)

    def load():
        with _db(request) as s:
            trip = trips.get_trip(s, ws.principal, installation_id, trip_id)
            return trips.trip_details(s, trip).job

    try:
        job = await run_in_threadpool(load)
    except NotFound as exc:
        return JSONResponse({"detail": exc.message}, status_code=404)
    progress = (job.progress or {}) if job else {}
    return JSONResponse({"status": job.status if job else None, "error": job.error if job else None,
                         "duration_s": job.duration_s if job else None,
                         "progress": {k: progress[k] for k in ("stage", "done", "total") if k in progress} or None},
                        headers={"Cache-Control": "no-store"})


# -- alarms ---------------------------------------------------------------------------------------

@router.get("/alarms")
async def alarms_page(request: Request, status: str = "open"):
    ws = await web_session(request)
    _need(ws)
    if status not in ("open", "acknowledged", "resolved", "all"):
        raise Invalid("the status filter must be open, acknowledged, resolved or all")

    def load():
        with _db(request) as s:
            rows = alarm_service.list_(s, ws.principal, None, None if status == "all" else status, limit=500)
            names = dict(s.execute(select(Installation.id, Installation.name).where(
                Installation.id.in_({a.installation_id for a in rows}))).all()) if rows else {}
            return rows, names

    rows, names = await run_in_threadpool(load)
    by_inst: dict[int, list[Alarm]] = {}
    for a in rows:  # newest first: installations in the order of their latest alarm
        by_inst.setdefault(a.installation_id, []).append(a)
    runs = [dict(r, installation_id=iid) for iid, alarms in by_inst.items() for r in alarm_ranges(alarms)]
    return render(request, "alarms.html", ws, alarms=rows, runs=runs, names=names, status_filter=status,
                  done=request.query_params.get("done"))


@router.post("/alarms/bulk")
async def alarms_bulk(request: Request):
    """Acknowledge or resolve the ticked alarms (admin); one transaction, all or none."""
    ws, form = await _checked_form(request, ("admin", "operator"))
    action = _one(form, "action")
    if action not in ("acknowledge", "resolve"):
        raise Invalid("choose acknowledge or resolve")
    try:  # a box may stand for a run of adjacent bins: "12,13,14"
        ids = sorted({int(x) for v in form.get("alarm", []) for x in v.split(",") if x.strip()})
    except ValueError:
        raise Invalid("alarm ids must be numbers") from None
    if not ids:
        raise Invalid("tick at least one alarm first")

    def apply():
        with _db(request) as s:
            for i in ids:
                a = alarm_service.get(s, ws.principal, i)
                if action == "acknowledge" and a.status == "acknowledged" and len(ids) > 1:
                    continue  # part of a run some of whose bins were acknowledged already
                alarm_service.transition(s, ws.principal, i, action)
            s.commit()

    await run_in_threadpool(apply)
    nxt = _safe_next(_one(form, "next"), "/alarms")
    sep = "&" if "?" in nxt else "?"
    return RedirectResponse(f"{nxt}{sep}done={quote(f'{len(ids)} alarm(s) {action}d')}", status_code=303)


# -- maintenance plan -----------------------------------------------------------------------------

PLAN_HORIZONS = ("7d", "14d", "30d", "90d", "365d")


@router.get("/plan")
async def plan_page(request: Request, horizon: str = "30d"):
    """The visits due within the horizon, earliest first, with each defect in the technician's words."""
    ws = await web_session(request)
    _need(ws)
    try:
        span = maintenance.parse_horizon(horizon)
    except ValueError as exc:
        raise Invalid(str(exc)) from None

    def load():
        with _db(request) as s:
            return maintenance.plan_public(maintenance.plan(s, ws.principal, span), span)

    plan = await run_in_threadpool(load)
    return render(request, "plan.html", ws, plan=plan, horizon=horizon, horizons=PLAN_HORIZONS,
                  exports={f: f"/api/v1/plan?{urlencode({'horizon': horizon, 'format': f})}" for f in ("csv", "ics")})


# -- upload ---------------------------------------------------------------------------------------

@router.get("/upload")
async def upload_page(request: Request, installation: int | None = None):
    ws = await web_session(request)
    _need(ws, ("admin", "uploader"))

    def load():
        with _db(request) as s:
            rows, _ = installations.list_(s, ws.principal, limit=1000)
            return [(i.id, i.name) for i in rows]

    insts = await run_in_threadpool(load)
    return render(request, "upload.html", ws, installations=insts, selected=installation)


EXT_FORMAT: dict[str, Format] = {".parquet": "parquet", ".pq": "parquet", ".csv": "csv", ".json": "json"}


@json_router.post("/upload/{installation_id}")
async def upload_file(request: Request, installation_id: int, filename: str = ""):
    """The browser's upload of one file (the raw body, as the API takes it), with the session and its
    CSRF header instead of an API key; answers JSON like the API (202, or the problems)."""
    ws = await web_session(request)
    check_csrf(request, ws, None)
    if ws.principal.role not in ("admin", "uploader"):
        raise Forbidden(f"uploading needs the role uploader or admin; you are signed in as {ws.principal.role}")
    fmt = EXT_FORMAT.get(Path(filename).suffix.lower())
    if fmt is None:
        raise Invalid(f"{filename or 'the file'}: not a trip log (.parquet, .csv or .json)",
                      [{"channel": None, "row": None, "message": "file name must end in .parquet, .csv or .json"}])
    acc = await trips.upload(request.app.state.liftmon, ws.principal, installation_id, request.stream(), fmt, {},
                             request.headers.get("content-length"))
    out = acc.model_dump()
    out["trip_url"] = f"/installations/{installation_id}/trips/{acc.trip_id}"
    return JSONResponse(out, status_code=202)


# -- study ----------------------------------------------------------------------------------------

STUDY_FORM_DEFAULTS = {"name": "", "preset": "test-bench", "models": "x1,x5,x5np", "sensors": "y5,y6", "trips": "2"}


def _study_list_context(request: Request, ws: WebSession) -> dict[str, Any]:
    data_dir = request.app.state.liftmon.settings.data_dir
    with _db(request) as s:
        jobs = list(s.scalars(select(Job).where(Job.tenant_id == ws.principal.tenant_id, Job.kind == studies.KIND)
                              .order_by(Job.id.desc()).limit(20)))
    return {"studies": studies.names(data_dir, ws.principal.tenant_id, request.app.state.liftmon.settings), "jobs": jobs,
            "root": studies.tenant_dir(data_dir, ws.principal.tenant_id), "form": dict(STUDY_FORM_DEFAULTS),
            "errors": {}, "presets": CONFIG_CHOICES["preset"]}


@router.get("/study")
async def study_list(request: Request):
    ws = await web_session(request)
    _need(ws)
    ctx = await run_in_threadpool(_study_list_context, request, ws)
    return render(request, "study_list.html", ws, **ctx)


def _split(v: str) -> list[str] | None:
    items = [x.strip() for x in v.replace(" ", ",").split(",") if x.strip()]
    return items or None


@router.post("/study/start")
async def study_start(request: Request):
    """Start a study job from the form (admin); the API's validation messages go next to the fields."""
    ws, form = await _checked_form(request, ("admin",))
    submitted = {k: _one(form, k, v).strip() for k, v in STUDY_FORM_DEFAULTS.items()}
    errors: dict[str, str] = {}
    body = None
    try:
        body = schemas.StudyCreate(name=submitted["name"], preset=submitted["preset"], models=_split(submitted["models"]),
                                   sensors=_split(submitted["sensors"]), trips=_num(submitted["trips"]) or 0)
    except ValidationError as exc:
        for e in exc.errors():
            field = str(e["loc"][0]) if e["loc"] else "form"
            errors.setdefault(field if field in submitted else "form", e["msg"].removeprefix("Value error, "))
    state = request.app.state.liftmon

    def start():
        with _db(request) as s:
            job = studies.start(s, ws.principal, body, state.settings.data_dir)
            s.commit()
            return job.id

    if body is not None:
        try:
            job_id = await run_in_threadpool(start)
            await run_in_threadpool(dispatch, state.sessions, state.queue, [job_id])
            return RedirectResponse(f"/study/{quote(body.name)}", status_code=303)
        except ServiceError as exc:
            errors["name" if exc.status_code == 409 else "form"] = exc.message
    ctx = await run_in_threadpool(_study_list_context, request, ws)
    ctx.update(form=submitted, errors=errors)
    return render(request, "study_list.html", ws, status=422, **ctx)


def _study_state(request: Request, ws: WebSession, name: str):
    """(results.json path or None, the tenant's latest job of this name or None)."""
    settings = request.app.state.liftmon.settings
    path = studies.results_path(settings.data_dir, ws.principal.tenant_id, name, settings)
    with _db(request) as s:
        job = studies.latest(s, ws.principal, name)
    return path, job


@router.get("/study/{name}")
async def study_page(request: Request, name: str):
    ws = await web_session(request)
    _need(ws)
    path, job = await run_in_threadpool(_study_state, request, ws, name)
    if path is None and job is None:
        raise NotFound(f"no study named {name!r}")
    if path is None or (job is not None and job.status in ("queued", "running")):
        return render(request, "study_job.html", ws, name=name, job=job)
    try:
        results = json.loads(path.read_text())
        figs = _study_figures(results)
    except (ValueError, KeyError, TypeError) as exc:
        raise Invalid(f"{path.name} of study {name!r} is not a selection study's results ({type(exc).__name__}: {exc})")
    return render(request, "study.html", ws, name=name, results=results, figs=figs, job=job)


@json_router.get("/study/{name}/status.json")
async def study_status(request: Request, name: str):
    """The study job's status and progress, polled by the study page while it runs."""
    ws = await current_session(request)
    if ws is None or ws.principal.role not in VIEW_ROLES:
        return JSONResponse({"detail": "sign in first"}, status_code=401)
    _, job = await run_in_threadpool(_study_state, request, ws, name)
    if job is None:
        return JSONResponse({"detail": f"no study job named {name!r}"}, status_code=404)
    return JSONResponse(studies.public(job).model_dump(mode="json"), headers={"Cache-Control": "no-store"})


def _study_figures(results: dict) -> dict[str, Any]:
    """Figure 6 as heatmaps: the cabin-friction RMSE (N), the PBH condition number (log10) and the
    covariance view (largest growth of an unknown input's variance over the trips)."""
    def rmse(r):
        u = "f_fric_c" if "f_fric_c" in r.get("rmse", {}) else ("tau" if "tau" in r.get("rmse", {}) else None)
        return r["rmse"].get(u) if u else None

    def pbh(r):
        c = r.get("pbh_cond")
        return math.log10(c) if c and c > 0 and math.isfinite(c) else None

    def growth(r):
        vals = list((r.get("covariance_growth") or {}).values())
        return max(vals) if vals else None

    return {"rmse": figures.study_heatmap(results, "Cabin friction RMSE (Figure 6)", rmse, "N", saturate_above=80),
            "pbh": figures.study_heatmap(results, "Observability: PBH condition number (log10)", pbh, "log10"),
            "cov": figures.study_heatmap(results, "Covariance view: largest variance growth of an unknown input",
                                         growth, "ratio")}
