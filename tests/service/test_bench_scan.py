"""The SYNTHETIC scan set writer: one UFF file per run, geometry dataset 15 + one dataset 58 per channel."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyuff

from calibration.synth import synth_run
from service.bench_data import SCAN_SEED, run_seeds, write_scan_dataset

SCAN = Path(__file__).resolve().parents[2] / "data" / "bench" / "scan"


def test_scan_files_hold_geometry_and_both_channels_of_one_path(tmp_path, bench_gear):
    m = write_scan_dataset(tmp_path, duration=2.0, channels=("lateral", "torsion"))
    assert m["synthetic"] is True and "SYNTHETIC" in m["warning"] and m["truth"]["C_phi"] == 3.0
    run = m["runs"][5]
    sets = pyuff.UFF(str(tmp_path / run["file"])).read_sets()
    assert [s["type"] for s in sets] == [15, 58, 58]
    assert list(sets[0]["x"]) == [0.0, 0.05] and sets[0]["z"][0] == -0.08
    assert [s["rsp_node"] for s in sets[1:]] == [1, 2] and [c["role"] for c in run["channels"]] == ["lateral",
                                                                                                     "torsion"]
    y, _ = synth_run(bench_gear, run["strut_outer_length"], run["speed"],
                     channels=[("lateral", 0.08), ("torsion", 0.05)], fs=2000, duration=2.0,
                     seed=run_seeds(SCAN_SEED, 12)[5])
    np.testing.assert_array_equal(np.asarray(sets[1]["data"]), y[:, 0])
    np.testing.assert_array_equal(np.asarray(sets[2]["data"]), y[:, 1])


def test_bundled_scan_set_is_labelled_synthetic_and_complete():
    m = json.loads((SCAN / "manifest.json").read_text())
    assert m["synthetic"] is True and len(m["runs"]) == 12
    assert m["truth"] == {"k_lambda": 1.0, "c_theta": 0.3, "C_phi": 3.0, "q": 1e-06}
    assert "SYNTHETIC" in (SCAN / "README.md").read_text()
    assert all((SCAN / r["file"]).exists() for r in m["runs"])


def _record_numbers_agree(directory: Path, manifest: dict) -> None:
    """Each channel's ``record`` is the API's record number (:func:`list_records`: datasets 58 only) of a record at
    the channel's node and direction."""
    from service.ingest.uff import list_records

    for run in manifest["runs"]:
        infos = {i.number: i for i in list_records(directory / run["file"])}
        for c in run["channels"]:
            info = infos[c["record"]]
            assert (info.node, info.direction, info.kind) == (c["node"], c["direction"], "response"), (run["id"], c)


def test_manifest_records_are_numbered_as_the_api_numbers_them(tmp_path):
    _record_numbers_agree(SCAN, json.loads((SCAN / "manifest.json").read_text()))
    for layout in ("dataset15", "psv"):
        out = tmp_path / layout
        _record_numbers_agree(out, write_scan_dataset(out, duration=2.0, layout=layout))
