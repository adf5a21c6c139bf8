"""An installation's own FMU as its twin: upload (validated, versioned), read, revert.

Stored on the data volume next to the raw trips, one directory per version::

    <data_dir>/twin_fmus/<installation_id>/v<N>/{twin.fmu, mapping.json, meta.json}
    <data_dir>/twin_fmus/<installation_id>/current.json   -> {"version": N} or {"version": null}

(versions are never overwritten; ``current.json`` is replaced atomically). With an object store
(``LIFTMON_STORAGE_URL=s3://...``) every file is also an object under the same path, published after it
is written and fetched by a process that lacks it (``current.json`` re-read every ``CURRENT_TTL_S``),
so the API that takes the upload and the worker that checks and runs it share no disk. An upload is staged
(``.staging-*``, after the checks that need no unpacking: size, zip, modelDescription.xml) and
queues a check job (``twin_fmu_check``); the worker runs every check in the FMU sandbox
(``liftcore.fmi.sandbox``: it opens as FMI 2.0 with a binary for this platform, the mapping binds,
fmpy's validation finds no problem, the analysis' outputs are mapped, a smoke run passes) and only
then makes it the next version and the current one. The service never unpacks or loads a tenant's
FMU outside the sandbox. Trips of the installation then run the FMU as their twin, in the sandbox,
once per trip (``liftcore.analysis``, ``twin_fmu``).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import io
import json
import os
import shutil
import tempfile
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.errors import Invalid, NotFound, PayloadTooLarge, SandboxMissing
from app.core.settings import Settings
from app.models import Job, utcnow
from app.services import installations
from app.services.tenants import Principal
from liftcore.analysis_config import TwinFMUConfig

MAX_FMU_BYTES = 64 * 1024 * 1024
SMOKE_TIMEOUT_S = 60.0
TRIP_TIMEOUT_S = 300.0
MEMORY_MB = 2048
#: the job that checks an uploaded FMU in the sandbox before it becomes the twin
CHECK_KIND = "twin_fmu_check"


@dataclass(frozen=True, slots=True)
class TwinFmuVersion:
    """One stored version of an installation's twin FMU: its ``meta.json`` (the fields in file order)."""

    installation_id: int
    sha256: str
    size: int
    uploaded_at: str  # ISO 8601, UTC
    uploaded_by_tenant: int
    has_mapping: bool
    requested_kind: str | None
    kind: str
    kinds: tuple[str, ...]
    model: str | None
    generation_tool: str | None
    states: int
    outputs: tuple[str, ...]
    inputs: tuple[str, ...]
    smoke: str
    version: int
    job_id: int | None = None  # the check job that made it (None: made before checks were jobs)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TwinFmuVersion:
        fields: dict[str, Any] = {f.name: tuple(d[f.name]) if isinstance(d[f.name], list) else d[f.name]
                                  for f in dataclasses.fields(cls) if f.name in d}
        return cls(**fields)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1)


def _root(settings: Settings, installation_id: int) -> Path:
    return settings.data_dir / "twin_fmus" / str(int(installation_id))


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    # readable by the FMU sandbox's own uid (under a root service); the data directory (0700)
    # keeps everyone else out
    os.fchmod(fd, 0o644)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


#: how long a process trusts its copy of an installation's current.json before reading the object store's
#: again (with an object store: the API and the workers on other hosts switch within this)
CURRENT_TTL_S = 5.0
_current_read: dict[str, float] = {}


def _current_version(settings: Settings, installation_id: int) -> int | None:
    f = _root(settings, installation_id) / "current.json"
    from app.services import rawstore

    if time.monotonic() - _current_read.get(str(f), -1e9) > CURRENT_TTL_S:
        rawstore.fetch(settings, f, fresh=True)
        _current_read[str(f)] = time.monotonic()
    if not f.exists():
        return None
    return json.loads(f.read_text()).get("version")


def _publish(settings: Settings, *paths: Path) -> None:
    from app.services import rawstore

    for p in paths:
        if p.is_file():
            rawstore.publish(settings, p)


def _fetch(settings: Settings, *paths: Path) -> None:
    from app.services import rawstore

    for p in paths:
        rawstore.fetch(settings, p)


def _published_versions(settings: Settings, installation_id: int) -> list[int]:
    """Version numbers whose meta.json the object store holds (none without one)."""
    from app.services import rawstore

    out = []
    for key in rawstore.published(settings, _root(settings, installation_id)):
        parts = key.split("/")
        if parts[-1] == "meta.json" and parts[-2][:1] == "v" and parts[-2][1:].isdigit():
            out.append(int(parts[-2][1:]))
    return out


def _meta(settings: Settings, installation_id: int, version: int) -> TwinFmuVersion:
    path = _root(settings, installation_id) / f"v{version}" / "meta.json"
    _fetch(settings, path)
    return TwinFmuVersion.from_json(json.loads(path.read_text()))


def _structure(fmu: bytes) -> None:
    """The checks that need no unpacking and no code of the FMU (the rest is the check job's)."""
    if len(fmu) > MAX_FMU_BYTES:
        raise PayloadTooLarge(f"FMU upload exceeds the limit of {MAX_FMU_BYTES} bytes")
    try:
        with zipfile.ZipFile(io.BytesIO(fmu)) as zf:
            names = set(zf.namelist())
    except zipfile.BadZipFile:
        raise Invalid("the FMU cannot be used: it is not a zip archive (an FMU is a zip file)") from None
    if "modelDescription.xml" not in names:
        raise Invalid("the FMU cannot be used: the archive has no modelDescription.xml")


def require_sandbox(settings: Settings) -> None:
    """:class:`SandboxMissing` (503) where the FMU sandbox cannot start and the operator has not
    allowed unsandboxed runs: a tenant's FMU never runs without it by default."""
    from liftcore.fmi import sandbox

    try:
        sandbox.require(settings.fmu_allow_unsandboxed)
    except sandbox.SandboxUnavailable as exc:
        raise SandboxMissing(str(exc)) from None


def upload(session: Session, settings: Settings, who: Principal, installation_id: int, fmu: bytes,
           mapping: dict | None, kind: str | None) -> Job:
    """Stage the FMU and its mapping and queue its check (a job of kind ``twin_fmu_check``): the
    FMU becomes the installation's twin only when the check passed (:func:`run_check`). The caller
    commits, then dispatches; ``discard_staged`` undoes the staging if the commit fails."""
    inst = installations.get(session, who, installation_id)  # NotFound for other tenants' installations
    _structure(fmu)
    require_sandbox(settings)
    root = _root(settings, installation_id)
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=root, prefix=".staging-"))
    try:
        _write_atomic(staging / "twin.fmu", fmu)
        if mapping is not None:
            _write_atomic(staging / "mapping.json", json.dumps(mapping, indent=1).encode())
        _publish(settings, staging / "twin.fmu", staging / "mapping.json")  # the check job may run elsewhere
        now = utcnow()
        job = Job(tenant_id=inst.tenant_id, installation_id=inst.id, trip_id=None, kind=CHECK_KIND, status="queued",
                  attempts=0, max_attempts=settings.job_max_attempts, created_at=now, updated_at=now,
                  params={"staging": staging.name, "sha256": hashlib.sha256(fmu).hexdigest(), "size": len(fmu),
                          "uploaded_at": dt.datetime.now(dt.timezone.utc).isoformat(),
                          "uploaded_by_tenant": who.tenant_id, "has_mapping": mapping is not None,
                          "requested_kind": kind, "created_by": {"key_id": who.key_id, "role": who.role}},
                  progress={"stage": "queued"})
        session.add(job)
        session.flush()
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return job


def discard_staged(settings: Settings, job: Job) -> None:
    assert job.installation_id is not None and job.params is not None  # a check job is made with both (upload)
    shutil.rmtree(_root(settings, job.installation_id) / job.params["staging"], ignore_errors=True)


def _version_of_job(settings: Settings, installation_id: int, job_id: int) -> int | None:
    """The version a check job already made (it promoted, then lost its lease before ``done``)."""
    root = _root(settings, installation_id)
    _fetch(settings, *(root / f"v{v}" / "meta.json" for v in _published_versions(settings, installation_id)))
    for d in root.glob("v*"):
        meta = d / "meta.json"
        if d.name[1:].isdigit() and meta.exists() and json.loads(meta.read_text()).get("job_id") == job_id:
            return int(d.name[1:])
    return None


def run_check(settings: Settings, job: Job) -> dict[str, Any]:
    """The check job's work: every check of the staged FMU in the sandbox (liftcore.fmi.isolation.check),
    then, if it passed, the FMU as the next version and the current one. Returns the job's progress:
    ``verdict`` ("passed" with ``version``, or "refused" with ``reasons``), ``checks``. Safe to run
    again after a crash: a version this job made is found, not made twice."""
    from liftcore.fmi import sandbox
    from liftcore.fmi.isolation import check

    assert job.installation_id is not None and job.params is not None  # a check job is made with both (upload)
    root = _root(settings, job.installation_id)
    done = _version_of_job(settings, job.installation_id, job.id)
    if done is not None:
        shutil.rmtree(root / job.params["staging"], ignore_errors=True)
        return {"stage": "done", "verdict": "passed", "version": done, "reasons": []}
    staging = root / job.params["staging"]
    _fetch(settings, staging / "twin.fmu", *((staging / "mapping.json",) if job.params["has_mapping"] else ()))
    if not (staging / "twin.fmu").exists():
        return {"stage": "done", "verdict": "refused", "reasons": ["the uploaded FMU is no longer staged"]}
    mapping_path = staging / "mapping.json" if job.params["has_mapping"] else None
    try:
        result = check(staging / "twin.fmu", mapping_path, job.params["requested_kind"],
                                timeout_s=SMOKE_TIMEOUT_S, memory_mb=MEMORY_MB,
                                unsandboxed=settings.fmu_allow_unsandboxed)
    except sandbox.SandboxUnavailable as exc:
        raise SandboxMissing(str(exc)) from None
    d = result.description
    checks = {"opened": result.error is None, "validation": list(result.problems),
              "missing_outputs": d.get("missing_for_analysis", []),
              "smoke": result.smoke.message if result.smoke else None}
    if not result.usable:
        shutil.rmtree(staging, ignore_errors=True)
        return {"stage": "done", "verdict": "refused", "reasons": result.reasons(), "checks": checks}
    assert result.smoke is not None  # a check that opened the FMU has run it (isolation.check)
    version = max([int(p.name[1:]) for p in root.glob("v*") if p.name[1:].isdigit()]
                  + _published_versions(settings, job.installation_id) + [0]) + 1
    while True:  # a concurrent check may take the number: take the next
        try:
            (root / f"v{version}").mkdir()
            break
        except FileExistsError:
            version += 1
    p = job.params
    meta = TwinFmuVersion(installation_id=int(job.installation_id), sha256=p["sha256"], size=p["size"],
                          uploaded_at=p["uploaded_at"], uploaded_by_tenant=p["uploaded_by_tenant"],
                          has_mapping=p["has_mapping"], requested_kind=p["requested_kind"], kind=d["kind"],
                          kinds=tuple(d["kinds"]), model=d["model"], generation_tool=d["generation_tool"],
                          states=d["states"], outputs=tuple(sorted(d["outputs"])), inputs=tuple(sorted(d["inputs"])),
                          smoke=result.smoke.message, version=version, job_id=job.id)
    _write_atomic(staging / "meta.json", meta.to_json().encode())
    final = root / f"v{version}"
    for f in staging.iterdir():
        os.replace(f, final / f.name)
    _publish(settings, *sorted(final.iterdir()))  # the version first, then the pointer to it
    _write_atomic(root / "current.json", json.dumps({"version": version}).encode())
    _publish(settings, root / "current.json")
    shutil.rmtree(staging, ignore_errors=True)
    return {"stage": "done", "verdict": "passed", "version": version, "reasons": [], "checks": checks}


def checks(session: Session, who: Principal, installation_id: int) -> list[Job]:
    """The installation's FMU checks, newest first."""
    inst = installations.get(session, who, installation_id)
    return list(session.scalars(select(Job).where(Job.installation_id == inst.id, Job.tenant_id == inst.tenant_id,
                                                  Job.kind == CHECK_KIND).order_by(Job.id.desc()).limit(100)))


def check_job(session: Session, who: Principal, installation_id: int, job_id: int) -> Job:
    inst = installations.get(session, who, installation_id)
    job = session.scalar(select(Job).where(Job.id == job_id, Job.installation_id == inst.id,
                                           Job.tenant_id == inst.tenant_id, Job.kind == CHECK_KIND))
    if job is None:
        raise NotFound(f"installation {installation_id} has no twin FMU check {job_id}")
    return job


def current(session: Session, settings: Settings, who: Principal, installation_id: int) -> TwinFmuVersion:
    installations.get(session, who, installation_id)
    version = _current_version(settings, installation_id)
    if version is None:
        raise NotFound(f"installation {installation_id} uses the native twin (no twin FMU)")
    return _meta(settings, installation_id, version)


def revert(session: Session, settings: Settings, who: Principal, installation_id: int) -> None:
    """Back to the native twin (the uploaded versions stay on disk)."""
    installations.get(session, who, installation_id)
    _write_atomic(_root(settings, installation_id) / "current.json", json.dumps({"version": None}).encode())
    _publish(settings, _root(settings, installation_id) / "current.json")


def twin_fmu_config(settings: Settings, installation_id: int) -> TwinFMUConfig | None:
    """The installation's current twin FMU and the limits its trip runs are held to, for its analysis
    configuration (``app.services.installations.analysis_config``); None for the native twin."""
    version = _current_version(settings, installation_id)
    if version is None:
        return None
    d = _root(settings, installation_id) / f"v{version}"
    meta = _meta(settings, installation_id, version)
    mapping = d / "mapping.json"
    _fetch(settings, d / "twin.fmu", *((mapping,) if meta.has_mapping else ()))
    return TwinFMUConfig(path=str(d / "twin.fmu"), mapping=str(mapping) if mapping.exists() else None,
                         kind=meta.kind, version=version, sha256=meta.sha256, timeout_s=TRIP_TIMEOUT_S,
                         memory_mb=MEMORY_MB, unsandboxed=settings.fmu_allow_unsandboxed)


def announce_sandbox(settings: Settings) -> str | None:
    """Say at start whether tenants' FMUs can run here: the sandbox's problem if it cannot start
    (FMU twins refused), loudly if the operator allowed unsandboxed runs. Returns the problem."""
    import logging

    from liftcore.fmi import sandbox

    log = logging.getLogger("app.fmu_sandbox")
    problem = sandbox.availability()
    if problem is None:
        log.info("FMU sandbox available: tenants' FMUs run in bubblewrap with seccomp")
    elif settings.fmu_allow_unsandboxed:
        log.warning("LIFTMON_FMU_ALLOW_UNSANDBOXED is set and the FMU sandbox cannot start (%s): TENANTS' FMUs RUN "
                    "UNSANDBOXED, AS THE SERVICE, WITH ITS DATA IN REACH. Only for a host whose every tenant you "
                    "trust.", problem)
    else:
        log.warning("FMU sandbox unavailable (%s): FMU twins are refused until it works", problem)
    return problem
