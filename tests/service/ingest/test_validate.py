"""Validation of samples and run metadata (no database)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.api.errors import error_status
from service.ingest.errors import FileTooLargeError, InvalidContentError, InvalidMetadataError
from service.ingest.metadata import RunMetadata, validate_metadata
from service.ingest.validate import (
    check_even_spacing,
    check_file_size,
    check_samples,
    ingest_flags,
    min_samples,
)
from tests.service.records import FS, velocity


def test_check_samples_accepts_a_good_record():
    check_samples(velocity(), FS)


@pytest.mark.parametrize("bad, code", [(np.nan, "non_finite"), (np.inf, "non_finite"), (-np.inf, "non_finite")])
def test_non_finite(bad, code):
    x = velocity()
    x[123] = bad
    with pytest.raises(InvalidContentError) as exc:
        check_samples(x, FS)
    assert exc.value.code == code and "sample 123" in str(exc.value)


def test_too_short():
    x = velocity(duration=29.0)
    with pytest.raises(InvalidContentError) as exc:
        check_samples(x, FS)
    assert exc.value.code == "too_short" and "30 s" in str(exc.value)
    assert min_samples(FS) == 30_000


def test_fs_below_band():
    with pytest.raises(InvalidContentError) as exc:
        check_samples(velocity(fs=100.0, duration=60.0), 100.0)
    assert exc.value.code == "fs_below_band" and "120" in str(exc.value)


def test_empty_and_constant():
    with pytest.raises(InvalidContentError) as exc:
        check_samples(np.array([]), FS)
    assert exc.value.code == "empty"
    with pytest.raises(InvalidContentError) as exc:
        check_samples(np.full(40_000, 0.5), FS)
    assert exc.value.code == "constant"


def test_even_spacing():
    t = np.arange(1000) / FS
    assert check_even_spacing(t) == pytest.approx(1 / FS)
    jitter = t + np.where(np.arange(1000) % 7 == 0, 0.02 / FS, 0.0)
    with pytest.raises(InvalidContentError):
        check_even_spacing(jitter)
    with pytest.raises(InvalidContentError):
        check_even_spacing(t[::-1])


def test_file_size_limit(tmp_path):
    p = tmp_path / "big.uff"
    p.write_bytes(b"x" * 2000)
    assert check_file_size(p, 2000) == 2000
    with pytest.raises(FileTooLargeError) as exc:
        check_file_size(p, 1999)
    assert exc.value.kind == "too_large" and error_status(exc.value)[0] == 413


def test_zero_run_flag():
    x = velocity()
    assert ingest_flags(x, FS) == []
    x[1000:1020] = 0.0
    assert ingest_flags(x, FS) == ["zero_run"]


def _meta(**kw):
    base = {"gear": "bench-uav", "strut_outer_length": 0.17, "speed": 5.0}
    base.update(kw)
    return RunMetadata(**base)


def test_defaults_from_gear():
    r = validate_metadata(_meta())
    assert (r.load, r.p_L, r.p_R, r.z_m) == (70.0, 1.0, 1.0, 0.08)
    assert r.defaults == ("load", "p_L", "p_R", "z_m")
    r = validate_metadata(_meta(load=65.0, z_m=0.09, p_L=0.9, p_R=1.1))
    assert r.defaults == () and r.z_m == 0.09


@pytest.mark.parametrize("kw, code", [
    ({"speed": 0.0}, "speed"), ({"speed": -5.0}, "speed"), ({"speed": math.nan}, "speed"),
    ({"strut_outer_length": 0.0}, "strut_outer_length"), ({"strut_outer_length": -0.1}, "strut_outer_length"),
    ({"load": -1.0}, "load"), ({"p_L": 0.0}, "p_L"), ({"z_m": 0.0}, "z_m"),
    ({"gear": "no-such-gear"}, "unknown_gear"), ({"gear": "paper-nlg"}, "z_m_missing"),
    ({"start_time": "yesterday"}, "start_time"),
])
def test_inconsistent_metadata(kw, code):
    with pytest.raises(InvalidMetadataError) as exc:
        validate_metadata(_meta(**kw))
    assert exc.value.code == code and exc.value.kind == "invalid_metadata"


def test_paper_gear_with_z_m():
    assert validate_metadata(_meta(gear="paper-nlg", z_m=0.5, strut_outer_length=1.688, speed=50.0)).z_m == 0.5


def test_from_mapping_aliases_and_unknown_fields():
    m = RunMetadata.from_mapping({"gear": "bench-uav", "l1": 0.14, "speed": 10, "fs": 2000.0, "p_l": 0.9})
    assert (m.strut_outer_length, m.sampling_rate, m.p_L) == (0.14, 2000.0, 0.9)
    with pytest.raises(InvalidMetadataError) as exc:
        RunMetadata.from_mapping({"gear": "bench-uav", "l1": 0.14, "speed": 10, "colour": "red"})
    assert exc.value.code == "unknown_field"
    with pytest.raises(InvalidMetadataError) as exc:
        RunMetadata.from_mapping({"gear": "bench-uav", "speed": 10})
    assert exc.value.code == "missing" and exc.value.field == "strut_outer_length"


def _condition(**kw):
    base = {"gear": "bench-uav", "strut_outer_length": 0.14, "speed": 10.0}
    if "l1" in kw:
        del base["strut_outer_length"]
    return {**base, **kw}


@pytest.mark.parametrize("kw, field", [
    ({"load": 1e300}, "load"), ({"load": 2e7}, "load"), ({"speed": 5e3}, "speed"), ({"z_m": 60.0}, "z_m"),
    ({"p_R": 4.0}, "p_R"), ({"sampling_rate": 1e300}, "sampling_rate"), ({"fs": 1e300}, "fs"),
    ({"l1": 51.0}, "l1"), ({"load": 5e-324}, "load"), ({"z_m": 5e-324}, "z_m"), ({"speed": 1e-300}, "speed"),
    ({"p_L": 1e-9}, "p_L"),
])
def test_absolute_bounds_name_the_field_as_sent_and_the_range(kw, field):
    """``load=1e300`` is refused, not only a load <= 0; the error names the field and range."""
    with pytest.raises(InvalidMetadataError) as exc:
        RunMetadata.from_mapping(_condition(**kw))
    assert exc.value.field == field
    assert "range [" in str(exc.value)
    assert error_status(exc.value)[0] == 422


@pytest.mark.parametrize("kw, field, sent", [
    ({"load": 1e6}, "load", "load"), ({"speed": 100.0}, "speed", "speed"), ({"l1": 0.5}, "strut_outer_length", "l1"),
    ({"p_l": 3.0}, "p_L", "p_l"),
])
def test_envelope_bounds_at_ingestion(kw, field, sent):
    """Within the absolute bounds but outside bench-uav's envelope: refused naming the field as sent and the range."""
    from service.ingest.metadata import check_envelope

    meta = RunMetadata.from_mapping(_condition(**kw))
    with pytest.raises(InvalidMetadataError) as exc:
        check_envelope(meta, validate_metadata(meta))
    assert exc.value.code == field and exc.value.field == sent
    assert "envelope" in str(exc.value)
    inside = RunMetadata.from_mapping({"gear": "bench-uav", "strut_outer_length": 0.14, "speed": 10.0})
    check_envelope(inside, validate_metadata(inside))  # defaults are the gear's nominal values: inside
