"""An installation's own FMU as its twin: upload (validated, versioned), read, revert.

Stored on the data volume next to the raw trips, one directory per version::

    <data_dir>/twin_fmus/<installation_id>/v<N>/{twin.fmu, mapping.json, meta.json}
    <data_dir>/twin_fmus/<installation_id>/current.json   -> {"version": N} or {"version": null}

(versions are never overwritten; ``current.json`` is replaced atomically). On upload the FMU is
checked before it becomes current: it opens as FMI 2.0 with a binary for this platform and the
mapping binds (``liftcore.fmi.importer``, XML and Python only), fmpy's validation finds no problem,
the analysis' outputs are mapped, and a smoke run passes in a child process with a wall-time and
memory limit (native code never runs in the API process). Trips of the installation then run the
FMU as their twin, in a limited child process per trip (``liftcore.analysis``, ``twin_fmu``).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from app.errors import Invalid, NotFound, PayloadTooLarge
from app.services import installations
from app.services.tenants import Principal
from app.settings import Settings

MAX_FMU_BYTES = 64 * 1024 * 1024
SMOKE_TIMEOUT_S = 60.0
TRIP_TIMEOUT_S = 300.0
MEMORY_MB = 2048


@dataclass(frozen=True, slots=True)
class FmuCheck:
    """What an FMU that passed :func:`check` offers: its kind(s), variables and the smoke run's verdict."""

    kind: str  # the FMI kind trips will run ("cs" or "me")
    kinds: tuple[str, ...]  # every kind the FMU offers
    model: str | None
    generation_tool: str | None
    states: int
    outputs: tuple[str, ...]  # liftmon quantities, sorted
    inputs: tuple[str, ...]
    smoke: str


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

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TwinFmuVersion:
        return cls(**{f.name: tuple(d[f.name]) if isinstance(d[f.name], list) else d[f.name]
                      for f in dataclasses.fields(cls)})

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1)


def _root(settings: Settings, installation_id: int) -> Path:
    return settings.data_dir / "twin_fmus" / str(int(installation_id))


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _current_version(settings: Settings, installation_id: int) -> int | None:
    f = _root(settings, installation_id) / "current.json"
    if not f.exists():
        return None
    return json.loads(f.read_text()).get("version")


def _meta(settings: Settings, installation_id: int, version: int) -> TwinFmuVersion:
    meta = json.loads((_root(settings, installation_id) / f"v{version}" / "meta.json").read_text())
    return TwinFmuVersion.from_json(meta)


def check(fmu_path: Path, mapping_path: Path | None, kind: str | None) -> FmuCheck:
    """Everything an upload must pass (module docstring); Invalid names the first failure."""
    from liftcore.fmi import importer

    try:
        ft = importer.FMUTwin(fmu_path, mapping_path, kind)
    except importer.FMUImportError as exc:
        raise Invalid(f"the FMU cannot be used: {exc}") from None
    with ft:
        d = importer.describe(ft)
    problems = importer.validate(fmu_path)
    if problems:
        raise Invalid(f"the FMU's modelDescription has {len(problems)} problem(s) (fmpy validation): "
                      + "; ".join(problems[:5]),
                      problems=[{"channel": "modelDescription.xml", "row": None, "message": p} for p in problems[:50]])
    if d["missing_for_analysis"]:
        raise Invalid(f"the FMU (with its mapping) gives no {', '.join(d['missing_for_analysis'])}, which the "
                      f"trip analysis needs: map them")
    smoke = importer.smoke_run(fmu_path, mapping_path, d["kind"], timeout_s=SMOKE_TIMEOUT_S, memory_mb=MEMORY_MB)
    if not smoke.ok:
        raise Invalid(f"the FMU failed its smoke run: {smoke.message}")
    return FmuCheck(kind=d["kind"], kinds=tuple(d["kinds"]), model=d["model"], generation_tool=d["generation_tool"],
                    states=d["states"], outputs=tuple(sorted(d["outputs"])), inputs=tuple(sorted(d["inputs"])),
                    smoke=smoke.message)


def upload(session: Session, settings: Settings, who: Principal, installation_id: int, fmu: bytes,
           mapping: dict | None, kind: str | None) -> TwinFmuVersion:
    """Check the FMU and its mapping and make them the installation's twin, as a new version."""
    installations.get(session, who, installation_id)  # NotFound for other tenants' installations
    if len(fmu) > MAX_FMU_BYTES:
        raise PayloadTooLarge(f"FMU upload exceeds the limit of {MAX_FMU_BYTES} bytes")
    root = _root(settings, installation_id)
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=root, prefix=".staging-"))
    try:
        (staging / "twin.fmu").write_bytes(fmu)
        mapping_path = None
        if mapping is not None:
            mapping_path = staging / "mapping.json"
            mapping_path.write_text(json.dumps(mapping, indent=1))
        result = check(staging / "twin.fmu", mapping_path, kind)
        version = max([int(p.name[1:]) for p in root.glob("v*") if p.name[1:].isdigit()] + [0]) + 1
        while True:  # a concurrent upload may take the number: take the next
            try:
                (root / f"v{version}").mkdir()
                break
            except FileExistsError:
                version += 1
        meta = TwinFmuVersion(installation_id=int(installation_id), sha256=hashlib.sha256(fmu).hexdigest(),
                              size=len(fmu), uploaded_at=dt.datetime.now(dt.timezone.utc).isoformat(),
                              uploaded_by_tenant=who.tenant_id, has_mapping=mapping is not None,
                              requested_kind=kind, **dataclasses.asdict(result), version=version)
        (staging / "meta.json").write_text(meta.to_json())
        final = root / f"v{version}"
        for f in staging.iterdir():
            os.replace(f, final / f.name)
        _write_atomic(root / "current.json", json.dumps({"version": version}).encode())
        return meta
    finally:
        shutil.rmtree(staging, ignore_errors=True)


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


def analysis_entry(settings: Settings, installation_id: int) -> dict[str, Any]:
    """``{"twin_fmu": {...}}`` for the analysis config of an installation with a current twin FMU, else {}
    (a fragment of the job's analysis config, a JSON document that liftcore.analysis reads: a dict)."""
    version = _current_version(settings, installation_id)
    if version is None:
        return {}
    d = _root(settings, installation_id) / f"v{version}"
    meta = _meta(settings, installation_id, version)
    mapping = d / "mapping.json"
    return {"twin_fmu": {"path": str(d / "twin.fmu"), "mapping": str(mapping) if mapping.exists() else None,
                         "kind": meta.kind, "version": version, "sha256": meta.sha256,
                         "timeout_s": TRIP_TIMEOUT_S, "memory_mb": MEMORY_MB}}
