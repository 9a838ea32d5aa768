"""Calibration from the database over every channel (the service side), SQLite and PostgreSQL:
the fit's inputs built from stored channels, the default vary set by the features present, ``features=``,
per-feature residuals in the stored result, and single-channel runs calibrated as before."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, selectinload

from service import tables
from service.calibrations import CalibrationRequest, bench_inputs, gear_of_row, run_calibration
from service.ingest import ingest, ingest_manifest
from service.ingest.queries import current_features
from tests.service.ingest.test_run_channels import _ingest_old_way

DATA = Path(__file__).resolve().parents[2] / "data" / "bench"
TRUTH = json.loads((DATA / "scan" / "manifest.json").read_text())["truth"]


def _used(engine):
    with Session(engine) as session:
        runs = session.scalars(select(tables.Run).options(selectinload(tables.Run.channels),
                                                          selectinload(tables.Run.features),
                                                          selectinload(tables.Run.gear)).order_by(tables.Run.id)).all()
        gear = gear_of_row(runs[0].gear)
        return bench_inputs(gear, [(r, current_features(r)) for r in runs])


def test_fit_inputs_hold_every_channel_and_old_runs_stay_single(engine):
    ingest(engine, DATA / "scan" / "H1-V05.uff", {"gear": "bench-uav", "strut_outer_length": 0.17, "speed": 5.0})
    _ingest_old_way(engine, DATA / "H2-V10.uff", {"gear": "bench-uav", "strut_outer_length": 0.14, "speed": 10.0})
    runs, measured = _used(engine)
    table = runs.channel_table()
    assert list(table.run) == [0, 0, 1] and table.role == ("lateral", "torsion", "lateral")
    assert list(table.position) == pytest.approx([0.08, 0.05, 0.08])
    assert measured.role == table.role
    assert list(measured.bending_available) == [True, False, False]  # old run: no bending features
    assert {"bending.frequency", "torsion.amplitude"} <= set(measured.present())


def test_a_scan_run_stores_the_correlation_of_its_features_and_the_fit_uses_it(engine):
    """Ingest measures the joint jackknife correlation of every feature of the run (migration 0008); an old
    run has none (independent features, as before)."""
    ingest(engine, DATA / "scan" / "H1-V05.uff", {"gear": "bench-uav", "strut_outer_length": 0.17, "speed": 5.0})
    _ingest_old_way(engine, DATA / "H2-V10.uff", {"gear": "bench-uav", "strut_outer_length": 0.14, "speed": 10.0})
    with Session(engine) as session:
        scan, old = session.scalars(select(tables.Run).order_by(tables.Run.id)).all()
        stored = scan.feature_correlation
        assert old.feature_correlation is None
    slots = stored["slots"]
    assert slots[:3] == ["1:frequency", "1:amplitude", "1:zeta"] and len(slots) == 12
    R = np.array([[np.nan if v is None else v for v in row] for row in stored["matrix"]])
    have = [i for i, s in enumerate(slots) if not np.isnan(R[i, i])]
    assert [slots[i] for i in have] == ["1:frequency", "1:amplitude", "1:zeta", "1:bending.frequency",
                                        "1:bending.amplitude", "1:bending.zeta", "2:frequency", "2:amplitude",
                                        "2:zeta"]  # torsion: no bending slots
    sub = R[np.ix_(have, have)]
    assert np.allclose(sub, sub.T) and np.allclose(np.diag(sub), 1.0) and np.all(np.abs(sub) <= 1.0 + 1e-12)
    # the two spots see one oscillation: their amplitudes' errors move together
    assert R[slots.index("1:amplitude"), slots.index("2:amplitude")] > 0.5
    runs, measured = _used(engine)
    assert measured.correlation.shape == (18, 18)
    assert np.isnan(measured.correlation[12:, :12]).all()       # runs are independent of each other
    assert np.isnan(measured.correlation[12:, 12:]).all()       # the old run: no correlation


@pytest.mark.study   # 12 scan runs ingested and calibrated (about 2 min); the fit itself: test_fit_channels.py
@pytest.mark.parametrize("backend", ["sqlite"])  # calibration maths: one backend (storage: both, elsewhere)
def test_scan_runs_calibrate_all_four_coefficients_by_default(engine):
    outcomes = ingest_manifest(engine, DATA / "scan")
    assert all(o.error is None for o in outcomes)
    cid = run_calibration(engine, CalibrationRequest(gear="bench-uav"))
    with Session(engine) as session:
        row = session.get(tables.Calibration, cid)
        assert row.status == "succeeded", row.error
        assert row.varied == ["k_lambda", "c_theta", "C_phi", "q"]
        for name in ("k_lambda", "C_phi", "q"):
            p = row.parameters[name]
            assert abs(p["value"] - TRUTH[name]) <= 3 * p["stderr"], (name, p, TRUTH[name])
            assert p["stderr"] <= 0.05 * TRUTH[name]  # determined, not merely fitted (60 s runs)
        # c_theta carries the linear model's form bias against nonlinear records (BENCH.md 10.1: +0.5 to 1.4 %
        # at 180 s; the statistical linearisation is not used here), several of its small standard errors: checked
        # relatively.
        assert abs(row.parameters["c_theta"]["value"] / TRUTH["c_theta"] - 1.0) <= 0.025
        assert set(row.result["features"]) >= {"bending.zeta", "torsion.frequency", "lateral.amplitude"}
        assert "sandwich" in row.result["identifiability"]["correlation"]
        assert "of 12 runs" in row.result["identifiability"]["correlation"]
        chans = row.result["residuals"][0]["channels"]
        assert [c["role"] for c in chans] == ["lateral", "torsion"]
        assert "bending.frequency" in chans[0]["residuals"] and "torsion.amplitude" in chans[1]["residuals"]
    main = run_calibration(engine, CalibrationRequest(gear="bench-uav", features=["main"]))
    with Session(engine) as session:
        row = session.get(tables.Calibration, main)
        assert row.status == "succeeded" and row.varied == ["k_lambda", "c_theta", "q"]
        assert row.result["features"] == ["lateral.frequency", "lateral.amplitude", "lateral.zeta"]
        assert row.options["features"] == ["main"]


def test_unknown_feature_is_refused_by_the_request():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="unknown feature"):
        CalibrationRequest(gear="bench-uav", features=["bending.colour"])


def test_stored_correlation_maps_to_the_channels_the_fit_uses():
    """A run whose channel 2 is `other` (not fitted): the fit's channels 1 and 3 get their own slots."""
    from types import SimpleNamespace

    from calibration.features import FEATURE_SLOTS
    from service.calibrations import run_correlation

    slots = [f"{c}:{f}" for c in (1, 2, 3) for f in FEATURE_SLOTS]
    M = [[None] * 18 for _ in range(18)]
    for i in range(18):
        M[i][i] = 1.0
    a, b = slots.index("1:amplitude"), slots.index("3:amplitude")
    M[a][b] = M[b][a] = 0.9
    o = slots.index("2:amplitude")
    M[a][o] = M[o][a] = 0.5   # a slot of the skipped channel must not leak in
    R = run_correlation(SimpleNamespace(feature_correlation={"slots": slots, "matrix": M}), [1, 3])
    assert R.shape == (12, 12)
    assert R[1, 7] == R[7, 1] == 0.9                       # 1:amplitude with 3:amplitude
    assert np.nansum(np.abs(R)) == pytest.approx(12 + 2 * 0.9)
    assert np.isnan(run_correlation(SimpleNamespace(feature_correlation=None), [1])).all()


def _make_edge(engine, run_id: int, *, bending: bool = False) -> None:
    """Store run ``run_id``'s primary (lateral) main features as an ``edge`` record does (no valid peak: no
    uncertainties); with ``bending`` also its bending peak unavailable and its torsion channel edge."""
    with Session(engine) as session:
        run = session.get(tables.Run, run_id)
        feats = current_features(run)
        feats.flags = ["edge"]
        feats.frequency_std = feats.amplitude_std = feats.zeta = feats.zeta_std = None
        feats.resolved = False
        for ch in run.channels:
            f = dict(ch.features)
            if ch.primary:
                f["main"] = {**f["main"], "flags": ["edge"], "frequency_std": None, "amplitude_std": None,
                             "zeta": None, "zeta_std": None, "resolved": False}
                if bending:
                    f["bending"] = {**f["bending"], "available": False, "reason": "no peak inside the band"}
            elif bending:
                f["main"] = {**f["main"], "flags": ["edge"], "frequency_std": None, "amplitude_std": None}
            ch.features = f
        session.commit()


@pytest.mark.parametrize("backend", ["sqlite"])  # calibration maths: one backend (storage: both, elsewhere)
def test_a_run_with_an_edge_main_peak_lends_its_other_features(engine):
    """One bad feature loses one feature: run 1's lateral main peak is at the band edge, so its lateral f_d,
    A_d, zeta_d are left out, but its bending and torsion features enter the fit; run 3 has nothing readable
    and is excluded, with a note."""
    from service.calibrations import _usable

    for name, L, V in (("H1-V05", 0.17, 5.0), ("H2-V10", 0.14, 10.0), ("H3-V20", 0.11, 20.0)):
        ingest(engine, DATA / "scan" / f"{name}.uff", {"gear": "bench-uav", "strut_outer_length": L, "speed": V})
    _make_edge(engine, 1)
    _make_edge(engine, 3, bending=True)
    with Session(engine) as session:
        runs = session.scalars(select(tables.Run).order_by(tables.Run.id)).all()
        assert [_usable(r) is not None for r in runs] == [True, True, False]
    runs_in, measured = _used(engine)
    assert measured.readable()[0].tolist() == [False, False, False, True, True, True]   # run 1 lateral
    assert measured.readable()[1, :3].all()                                           # run 1 torsion
    cid = run_calibration(engine, CalibrationRequest(gear="bench-uav", vary=["c_theta"]))
    with Session(engine) as session:
        row = session.get(tables.Calibration, cid)
        assert row.status == "succeeded", row.error
        assert [cr.run_id for cr in row.runs] == [1, 2]
        chans = row.result["residuals"][0]["channels"]
        assert set(chans[0]["residuals"]) == {"bending.frequency", "bending.amplitude", "bending.zeta"}
        assert set(chans[1]["residuals"]) == {"torsion.frequency", "torsion.amplitude", "torsion.zeta"}
        assert row.result["ndata"] == 6 + 9      # run 1: bending + torsion; run 2: every feature
        assert [(e["run"], e["channel"], e["feature"], e["reason"]) for e in row.result["left_out"]] == [
            (1, "1/1", f"lateral.{k}", "edge: no valid peak") for k in ("frequency", "amplitude", "zeta")]
        notes = " | ".join(row.warnings)
        assert "runs [3] excluded" in notes
        assert "lateral.frequency, lateral.amplitude, lateral.zeta of run 1 channel 1/1 (edge: no valid peak)" \
            in notes
