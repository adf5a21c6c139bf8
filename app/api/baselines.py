"""An installation's learned deviation baseline and its alarm rule: show, reset, relearn, configure."""

from __future__ import annotations

from fastapi import APIRouter

from app import schemas
from app.api.common import Id
from app.api.deps import Admin, SessionDep, Viewer
from app.services import baselines, installations, maintenance

router = APIRouter(tags=["alarms"])


@router.get("/installations/{installation_id}/baseline", response_model=schemas.BaselinePublic)
def show_baseline(installation_id: Id, s: SessionDep, who: Viewer):
    """The learned baseline per direction (centre and spread per rail-height bin) and whether it is still learning."""
    return baselines.show(s, installations.get(s, who, installation_id))


@router.post("/installations/{installation_id}/baseline/reset", response_model=schemas.BaselinePublic)
def reset_baseline(installation_id: Id, s: SessionDep, who: Admin):
    """Forget the baseline (admin): the installation learns again from its next trips."""
    inst = baselines.reset(s, installations.get(s, who, installation_id))
    s.commit()
    return baselines.show(s, inst)


@router.post("/installations/{installation_id}/baseline/relearn", response_model=schemas.BaselinePublic)
def relearn_baseline(installation_id: Id, s: SessionDep, who: Admin, body: schemas.RelearnRequest | None = None):
    """Learn the baseline now from the latest stored trips (admin), e.g. after a repair or a calibration."""
    inst = baselines.relearn(s, installations.get(s, who, installation_id), body.trips if body else None)
    s.commit()
    return baselines.show(s, inst)


@router.get("/installations/{installation_id}/alarm-rule", response_model=schemas.AlarmConfig)
def read_alarm_rule(installation_id: Id, s: SessionDep, who: Viewer):
    """The installation's alarm rule."""
    return schemas.AlarmConfig(**installations.get(s, who, installation_id).alarm_config)


@router.put("/installations/{installation_id}/alarm-rule", response_model=schemas.AlarmConfig)
def replace_alarm_rule(installation_id: Id, body: schemas.AlarmConfig, s: SessionDep, who: Admin):
    """Replace the installation's alarm rule (admin); a rule that could never fire is refused with 422."""
    inst = maintenance.update_installation(s, who, installation_id, schemas.InstallationUpdate(alarms=body))
    s.commit()
    return schemas.AlarmConfig(**inst.alarm_config)
