"""Record readers: UFF 58 / 58b (written with pyuff here), CSV and TXT; selection, units, refusals."""

from __future__ import annotations

import numpy as np
import pytest

from service.api.errors import error_status
from service.ingest import list_records, parse_unit, read_record, uff
from service.ingest.errors import (
    InvalidContentError,
    InvalidMetadataError,
    RecordSelectionError,
    UnsupportedFormatError,
)
from tests.service.records import (
    FS,
    dataset,
    velocity,
    write_58b_single,
    write_csv,
    write_txt,
    write_uff,
)


@pytest.fixture(scope="module")
def v() -> np.ndarray:
    return velocity(seed=3)


# ------------------------------------------------------------------------------------------ round trips


def test_uff58b_double_round_trip_exact(tmp_path, v):
    path = write_uff(tmp_path / "r.uff", [dataset(v, binary=True, node=7, direction=-3)])
    rec = read_record(path)
    assert rec.format == "uff58b" and rec.dtype == "<f8"
    assert np.array_equal(rec.samples, v)  # bit-exact
    assert rec.sampling_rate == FS and rec.details["sampling_rate_source"] == "integer"
    assert (rec.quantity, rec.unit, rec.si_scale) == ("velocity", "m/s", 1.0)
    assert (rec.node, rec.direction, rec.number, rec.n_records) == (7, -3, 1, 1)
    assert rec.n_samples == v.size and rec.duration == pytest.approx(v.size / FS)


def test_uff58_ascii_round_trip(tmp_path, v):
    path = write_uff(tmp_path / "r.unv", [dataset(v, binary=False)])
    rec = read_record(path)
    assert rec.format == "uff58" and rec.dtype == "<f8"
    # ASCII 58 carries 12 significant digits (%20.11e).
    np.testing.assert_allclose(rec.samples, v, rtol=1e-11, atol=1e-11 * np.abs(v).max())
    assert rec.sampling_rate == FS


def test_uff58b_single_precision_kept_as_float32(tmp_path, v):
    path = write_58b_single(tmp_path / "single.uff", v)
    rec = read_record(path)
    assert rec.dtype == "<f4"
    assert np.array_equal(rec.samples, v.astype(np.float32))


def test_csv_time_and_value_round_trip_exact(tmp_path, v):
    path = write_csv(tmp_path / "r.csv", v, header="time [s],velocity [mm/s]")
    rec = read_record(path)
    assert rec.format == "csv" and np.array_equal(rec.samples, v)
    assert (rec.quantity, rec.unit, rec.si_scale) == ("velocity", "mm/s", 1e-3)
    assert rec.sampling_rate == FS


@pytest.mark.parametrize("sep, header", [(";", "t (s);v (m/s)"), ("\t", "t [s]\tv [m/s]"), (" ", "t [s] v [m/s]")])
def test_csv_separators(tmp_path, v, sep, header):
    rec = read_record(write_csv(tmp_path / "r.csv", v, header=header, sep=sep))
    assert np.array_equal(rec.samples, v) and rec.unit == "m/s"


def test_txt_one_column_needs_fs(tmp_path, v):
    path = write_txt(tmp_path / "r.txt", v)
    rec = read_record(path, fs=FS)
    assert rec.format == "txt" and np.array_equal(rec.samples, v) and rec.sampling_rate == FS
    with pytest.raises(InvalidMetadataError) as exc:
        read_record(path)
    assert exc.value.code == "fs_missing" and "sampling rate [Hz]" in str(exc.value)


def test_text_without_unit_needs_unit(tmp_path, v):
    path = write_txt(tmp_path / "r.txt", v, header=None)
    with pytest.raises(InvalidMetadataError) as exc:
        read_record(path, fs=FS)
    assert exc.value.code == "unit"
    rec = read_record(path, fs=FS, unit="µm/s")
    assert (rec.quantity, rec.si_scale) == ("velocity", 1e-6)


# ------------------------------------------------------------------------------------------ selection


@pytest.fixture
def multi(tmp_path, v):
    sets = [dataset(v, node=1, direction=2), dataset(v * 2, node=1, direction=3),
            dataset(v * 3, node=2, direction=2, binary=False)]
    return write_uff(tmp_path / "multi.uff", sets)


def test_multi_record_without_selector_lists_records(multi):
    with pytest.raises(RecordSelectionError) as exc:
        read_record(multi)
    msg = str(exc.value)
    assert "holds 3 records" in msg and "by its number (1-3)" in msg and "by node and direction" in msg
    assert msg.count("time response (1)") == 3 and "velocity [m/s]" in msg and "+Y" in msg and "+Z" in msg
    assert exc.value.kind == "invalid_metadata"


def test_multi_record_select_by_number_and_node_direction(multi, v):
    assert np.array_equal(read_record(multi, record=2).samples, v * 2)
    rec = read_record(multi, node=2, direction="+Y")
    assert rec.number == 3 and rec.format == "uff58" and rec.n_records == 3
    assert read_record(multi, node=1, direction=3).number == 2
    infos = list_records(multi)
    assert [(i.number, i.node, i.direction, i.n_samples) for i in infos] == [
        (1, 1, 2, v.size), (2, 1, 3, v.size), (3, 2, 2, v.size)]


@pytest.mark.parametrize("kwargs", [{"record": 4}, {"record": 0}, {"node": 9, "direction": 2}, {"node": 1},
                                    {"record": 1, "node": 1, "direction": 2}])
def test_bad_selection(multi, kwargs):
    with pytest.raises(RecordSelectionError) as exc:
        read_record(multi, **kwargs)
    assert "--" not in str(exc.value)  # the same message serves the API and the CLI: it names no CLI flag


@pytest.mark.parametrize("header, kwargs, code", [
    ("# velocity [m/s]", {"fs": FS, "record": 2}, "record_selection"),
    ("# velocity [m/s]", {"fs": FS, "node": 1, "direction": 2}, "record_selection"),
    (None, {"fs": FS}, "unit"),
    ("# velocity [m/s]", {}, "fs_missing"),
])
def test_text_refusals_name_no_cli_flag(tmp_path, v, header, kwargs, code):
    path = write_txt(tmp_path / "r.txt", v, header=header)
    with pytest.raises(InvalidMetadataError) as exc:
        read_record(path, **kwargs)
    assert exc.value.code == code and "--" not in str(exc.value)


# ------------------------------------------------------------------------------------------ quantities


@pytest.mark.parametrize("label, quantity, scale", [
    ("m/s", "velocity", 1.0), ("mm/s", "velocity", 1e-3), ("µm/s", "velocity", 1e-6), ("um/s", "velocity", 1e-6),
    ("m", "displacement", 1.0), ("mm", "displacement", 1e-3), ("µm", "displacement", 1e-6),
    ("m/s2", "acceleration", 1.0), ("m/s²", "acceleration", 1.0), ("m/s^2", "acceleration", 1.0),
    ("g", "acceleration", 9.80665),
])
def test_parse_unit(label, quantity, scale):
    assert parse_unit(label) == (quantity, scale)


@pytest.mark.parametrize("label, name", [("Pa", "pressure"), ("N", "force"), ("V", "voltage"), ("kPa", "pressure")])
def test_parse_unit_refuses_other_quantities(label, name):
    with pytest.raises(InvalidContentError) as exc:
        parse_unit(label)
    assert exc.value.code == "unsupported_quantity" and name in str(exc.value) and label in str(exc.value)


@pytest.mark.parametrize("spec, unit, quantity, scale", [
    (8, "mm", "displacement", 1e-3), (8, "µm", "displacement", 1e-6), (12, "g", "acceleration", 9.80665),
    (12, "m/s2", "acceleration", 1.0), (11, "mm/s", "velocity", 1e-3), (11, "NONE", "velocity", 1.0),
    (0, "µm/s", "velocity", 1e-6),
])
def test_uff_quantities(tmp_path, v, spec, unit, quantity, scale):
    rec = read_record(write_uff(tmp_path / "q.uff", [dataset(v, spec_type=spec, unit=unit)]))
    assert (rec.quantity, rec.si_scale) == (quantity, scale)
    np.testing.assert_array_equal(rec.si(), v * scale)


def test_microphone_record_refused(tmp_path, v):
    path = write_uff(tmp_path / "mic.uff", [dataset(v, spec_type=15, unit="Pa")])
    with pytest.raises(InvalidContentError) as exc:
        read_record(path)
    assert exc.value.code == "unsupported_quantity" and "pressure" in str(exc.value) and "Pa" in str(exc.value)


def test_force_by_label_refused(tmp_path, v):
    with pytest.raises(InvalidContentError) as exc:
        read_record(write_uff(tmp_path / "f.uff", [dataset(v, spec_type=0, unit="N")]))
    assert exc.value.code == "unsupported_quantity" and "force" in str(exc.value)


def test_type_and_label_disagree(tmp_path, v):
    with pytest.raises(InvalidContentError) as exc:
        read_record(write_uff(tmp_path / "x.uff", [dataset(v, spec_type=11, unit="m/s2")]))
    assert exc.value.code == "inconsistent_quantity"


def test_psd_record_refused(tmp_path, v):
    path = write_uff(tmp_path / "psd.uff", [dataset(np.abs(v[:2000]), func_type=9)])
    with pytest.raises(InvalidContentError) as exc:
        read_record(path)
    assert exc.value.code == "not_time_response" and "power spectral density" in str(exc.value)


# ------------------------------------------------------------------------------------------ sampling rate


def test_header_dt_has_six_digits_given_fs_wins(tmp_path, v):
    fs = 2048.0  # dt = 4.8828125e-4, written as 4.88281e-04
    path = write_uff(tmp_path / "r.uff", [dataset(v, fs)])
    rec = read_record(path)
    assert rec.sampling_rate == fs  # snapped to the integer within the header's precision
    assert read_record(path, fs=fs).details["sampling_rate_source"] == "given"
    with pytest.raises(InvalidMetadataError) as exc:
        read_record(path, fs=2000.0)
    assert exc.value.code == "fs_mismatch"


def test_non_integer_rate_from_header(tmp_path, v):
    fs = 1234.5678
    rec = read_record(write_uff(tmp_path / "r.uff", [dataset(v, fs)]))
    assert rec.details["sampling_rate_source"] == "file"
    assert rec.sampling_rate == pytest.approx(fs, rel=1e-5)
    precise = read_record(tmp_path / "r.uff", fs=fs)
    assert precise.sampling_rate == fs


def test_uneven_storage_with_even_times_accepted(tmp_path, v):
    x = np.arange(v.size) / FS
    rec = read_record(write_uff(tmp_path / "u.uff", [dataset(v, even=False, x=x)]))
    assert rec.sampling_rate == FS and np.array_equal(rec.samples, v)


def test_uneven_storage_ascii_six_digit_times_accepted(tmp_path, v):
    # pyuff writes an uneven abscissa as %13.5e: at 35 s, 1 ms steps are resolved only to ~0.2 ms.
    x = np.arange(v.size) / FS
    rec = read_record(write_uff(tmp_path / "u.uff", [dataset(v, even=False, x=x, binary=False)]))
    assert rec.sampling_rate == FS and rec.n_samples == v.size


def test_uneven_uff_refused(tmp_path, v):
    x = np.arange(v.size) / FS
    x[1000:] += 0.5 / FS  # a half-sample jump
    with pytest.raises(InvalidContentError) as exc:
        read_record(write_uff(tmp_path / "u.uff", [dataset(v, even=False, x=x)]))
    assert exc.value.code == "uneven_sampling"


def test_uneven_csv_refused(tmp_path, v):
    t = np.arange(v.size) / FS
    t = np.delete(t, 5000)  # a missing sample
    with pytest.raises(InvalidContentError) as exc:
        read_record(write_csv(tmp_path / "u.csv", v[: t.size], times=t))
    assert exc.value.code == "uneven_sampling" and "uneven sampling" in str(exc.value)


# ------------------------------------------------------------------------------------------ broken files


def test_empty_file(tmp_path):
    (tmp_path / "e.uff").write_bytes(b"")
    with pytest.raises(InvalidContentError) as exc:
        read_record(tmp_path / "e.uff")
    assert exc.value.code == "empty"


def test_truncated_58b(tmp_path, v):
    path = write_uff(tmp_path / "t.uff", [dataset(v)])
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(InvalidContentError) as exc:
        read_record(path)
    assert exc.value.code == "truncated"


def test_value_count_mismatch_is_truncated(tmp_path, v):
    path = write_uff(tmp_path / "t.uff", [dataset(v)])
    raw = path.read_bytes()
    path.write_bytes(raw[: -7 - 800] + b"    -1\n")  # 100 values cut, the delimiter kept
    with pytest.raises(InvalidContentError) as exc:
        read_record(path)
    assert exc.value.code == "truncated" and "announces" in str(exc.value)


def test_corrupt_header(tmp_path, v):
    path = write_uff(tmp_path / "c.uff", [dataset(v, binary=False)])
    lines = path.read_text().splitlines(keepends=True)
    lines[8] = "    garbage in record seven\n"
    path.write_text("".join(lines))
    with pytest.raises(InvalidContentError) as exc:
        read_record(path)
    assert exc.value.code == "corrupt"


@pytest.mark.parametrize(("name", "text", "code", "named"), [
    pytest.param("x.uff", "hello\n", "corrupt", "", id="not-uff-named-uff"),
    pytest.param("x.csv", "t,v\n0,1\n0.001,abc\n", "corrupt", "", id="text-not-numbers"),
    pytest.param("x.csv", "t,vx,vy\n0,1,2\n0.001,1,2\n", "columns", "vx", id="text-too-many-columns"),
])
def test_unreadable_text(tmp_path, name, text, code, named):
    (tmp_path / name).write_text(text)
    with pytest.raises(InvalidContentError) as exc:
        read_record(tmp_path / name)
    assert exc.value.code == code and named in str(exc.value)


def test_binary_non_uff_is_unsupported(tmp_path):
    (tmp_path / "x.wav").write_bytes(b"RIFF\x00\x00\x00\x00WAVEfmt " + bytes(range(256)) * 10)
    with pytest.raises(UnsupportedFormatError) as exc:
        read_record(tmp_path / "x.wav")
    assert exc.value.kind == "unsupported_format" and error_status(exc.value) == (415, "unsupported_format")


def test_binary_retried_through_fix_58b(tmp_path, v, monkeypatch):
    path = write_uff(tmp_path / "r.uff", [dataset(v)])
    real = uff._UffFile.read
    calls = []

    def flaky(self, number, header_only=False):
        calls.append((self.path, header_only))
        if self.path == path and not header_only:  # pyuff fails on the original, as on some commercial 58b files
            raise InvalidContentError("simulated pyuff failure", code="corrupt")
        return real(self, number, header_only)

    monkeypatch.setattr(uff._UffFile, "read", flaky)
    rec = read_record(path)
    assert rec.details["fixed_with_fix_58b"] is True and np.array_equal(rec.samples, v)
    assert calls[-1][0] != path and not calls[-1][1]  # the data came from the fixed copy
    assert not list(tmp_path.glob("*_fixed*"))  # the fixed copy is not left beside the original


def test_fix_58b_failure_reports_the_original_error(tmp_path, v, monkeypatch):
    path = write_uff(tmp_path / "r.uff", [dataset(v)])
    monkeypatch.setattr(uff._UffFile, "read", lambda self, number, header_only=False: (_ for _ in ()).throw(
        InvalidContentError("simulated pyuff failure", code="corrupt")) if not header_only else {
        "func_type": 1, "num_pts": v.size, "binary": 1, "abscissa_inc": 1e-3, "ordinate_spec_data_type": 11})
    with pytest.raises(InvalidContentError, match="simulated"):
        read_record(path)


def test_start_time_from_id_line_3(tmp_path, v):
    d = dataset(v)
    d["id3"] = "14-Dec-25 10:11:12 bench run"
    rec = read_record(write_uff(tmp_path / "d.uff", [d]))
    assert rec.start_time is not None and rec.start_time.isoformat() == "2025-12-14T10:11:12+00:00"


# ----------------------------------------------------------------------------- fields named as the user sent them


def test_refusals_name_the_field_the_user_sent(tmp_path, v, multi):
    """``unit=furlongs`` reported ``file``, a mismatched ``sampling_rate`` reported ``fs``, ``direction=zz``
    reported ``node``; each now names the form field the user sent."""
    uff_path = write_uff(tmp_path / "r.uff", [dataset(v, FS)])
    csv_path = write_csv(tmp_path / "r.csv", v)
    cases = [(dict(path=uff_path, unit="furlongs"), "unit"), (dict(path=csv_path, unit="furlongs"), "unit"),
             (dict(path=uff_path, fs=FS * 1.5), "sampling_rate"), (dict(path=multi, direction="zz"), "direction"),
             (dict(path=multi, node=1, direction="zz"), "direction")]
    for kwargs, field in cases:
        with pytest.raises(InvalidMetadataError) as exc:
            read_record(**kwargs)
        assert exc.value.field == field, (kwargs, exc.value.field, str(exc.value))
        assert "--" not in str(exc.value) and error_status(exc.value)[0] == 422
