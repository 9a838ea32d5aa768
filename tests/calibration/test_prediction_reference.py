"""The numbers of predictions, critical speeds and banded maps do not move when their code is made faster.

Each case of :mod:`tests.calibration.prediction_cases` (conditions with none, one and two critical speeds, sample
uncertainty, another model variant, bench features at a stable condition, the nominal critical-speed search of
two gears, a banded map with its Hopf curves) is recomputed and compared with the stored output of the code before
the speed work (``data/prediction_reference.json``): every float to 1e-9 relative, verdicts, labels and counts
exactly, but for two kinds of number that rounding moves from one CPU to another (the reference was stored on
another machine): a root search's ``residual`` (Re lambda at the root [1/s], rounding level, 1e-14 here and 7e-14
there) to 1e-12 absolute, and the predicted bench features' standard uncertainties, whose peak-fit sensitivities
are finite differences that magnify rounding (3e-6 relative apart between two machines), to 1e-5 relative.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from tests.calibration.prediction_cases import CASES, run_case

REFERENCE = json.loads((Path(__file__).parent / "data" / "prediction_reference.json").read_text())
#: Keys the outputs gained after the reference was stored (no number of the reference moves with them): the
#: predicted features' ``source``.
ADDED = {"source"}


def _same(new, old, path: str = "") -> None:
    if isinstance(old, dict):
        assert set(new) - (ADDED - set(old)) == set(old), path
        for k in old:
            _same(new[k], old[k], f"{path}.{k}")
    elif isinstance(old, list):
        assert isinstance(new, list) and len(new) == len(old), path
        for i, (a, b) in enumerate(zip(new, old, strict=True)):
            _same(a, b, f"{path}[{i}]")
    elif isinstance(old, float) and not isinstance(old, bool):
        assert isinstance(new, float | int) and not isinstance(new, bool), path
        if math.isnan(old):
            assert math.isnan(new), path
        elif path.endswith(".residual"):
            assert abs(new - old) <= 1e-12, path
        elif ".predicted." in path and path.endswith("_std"):
            assert new == pytest.approx(old, rel=1e-5), path
        else:
            assert new == pytest.approx(old, rel=1e-9, abs=1e-300), path
    else:
        assert type(new) is type(old) and new == old, path


def test_the_reference_covers_crossings_and_a_band():
    assert {len(REFERENCE[n]["critical_speeds"]) for n in CASES if CASES[n][0] == "predict"} >= {0, 1, 2}
    assert REFERENCE["banded map 150 N"]["band"]["boundaries"] and REFERENCE["banded map 150 N"]["map"]["curves"]


@pytest.mark.parametrize("name", list(CASES))
def test_outputs_equal_the_stored_reference(name):
    _same(run_case(name), REFERENCE[name], name)
