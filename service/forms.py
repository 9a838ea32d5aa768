"""What the dashboard's condition forms (the prediction and the stability map) offer, per gear: its envelope,
nominal load F_z [N] and strut outer length L1 [m] from its gear file, and the L1 values its runs were measured at
[m]. Nothing here is derived from the model."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service import gears, tables
from service.runs import tested_lengths

__all__ = ["condition_forms", "gear_envelopes"]


def calibrated_gears(session: Session) -> set[str]:
    """The names of the gears with at least one succeeded calibration."""
    return set(session.scalars(select(tables.Calibration.gear_name)
                               .where(tables.Calibration.status == "succeeded").distinct()))


def gear_envelopes(session: Session) -> dict[str, dict[str, Any]]:
    """Per gear name: its ``envelope``, nominal ``load`` [N] and ``L1`` [m] (0 when the file gives none), parsed
    once per gear content and process (:func:`service.gears.form_views`), and ``calibrated``: whether the gear has
    a succeeded calibration (the forms open on a calibrated gear, whose ``latest`` calibration exists)."""
    out = {}
    done = calibrated_gears(session)
    for name, view in gears.form_views(session).items():
        d = view["defaults"]
        out[name] = {"envelope": view["envelope"], "load": float(d.get("load", 0) or 0),
                     "L1": float(d.get("L1", 0) or 0), "calibrated": name in done}
    return out


def condition_forms(session: Session) -> dict[str, dict[str, Any]]:
    """``{"gears": gear_envelopes(...), "tested": tested_lengths(...)}``: the forms' gears and, per gear, the
    strut outer lengths measured [m]."""
    return {"gears": gear_envelopes(session), "tested": tested_lengths(session)}
