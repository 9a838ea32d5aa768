"""Conformance of the API with its own OpenAPI document, and honest reading of odd files: a 405 lists every
method of the path (as the document does), a literal path read by another route's template is a 405, not a
422; reads are documented as needing no key; a 58b record whose header byte count disagrees with its values is
read and says so (``read_leniently``), on SQLite and PostgreSQL."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from service.ingest.readers import read_record
from tests.service.api_support import FS, META, auth

SQLITE_ONLY = pytest.mark.parametrize("backend", ["sqlite"], indirect=True)


def _wrong_byte_count(src, dst, stated: int):
    raw = src.read_bytes()
    lines = raw.splitlines(keepends=True)
    assert lines[1].startswith(b"    58b")
    fields = lines[1][:-1]
    right = fields[31:43]
    lines[1] = fields[:31] + f"{stated:12d}".encode() + fields[43:] + b"\n"
    assert int(right) != stated
    dst.write_bytes(b"".join(lines))
    return dst, int(right)


def test_a_58b_header_byte_count_that_disagrees_is_read_and_said(records, tmp_path):
    good = records.uff58b("bytes.uff")
    assert "read_leniently" not in read_record(good).details
    for stated in (0, 123, 10**11):
        path, right = _wrong_byte_count(good, tmp_path / f"b{stated}.uff", stated)
        rec = read_record(path)
        assert rec.n_samples == records.samples.size and rec.sampling_rate == FS
        assert rec.details["header_byte_count"] == stated
        assert f"announces {stated} bytes" in rec.details["read_leniently"] and str(right) in rec.details[
            "read_leniently"]


def test_an_upload_read_leniently_says_so(client, keys, records, tmp_path):
    path, _ = _wrong_byte_count(records.uff58b("lenient.uff"), tmp_path / "lenient.uff", 16)
    with open(path, "rb") as fh:
        r = client.post("/api/v1/runs", files={"file": ("lenient.uff", fh)}, data=META,
                        headers=auth(keys["uploader"]))
    assert r.status_code == 201, r.text
    assert "read_leniently" in r.json()["flags"]
    with open(records.uff58b("exact.uff", scale=1.5), "rb") as fh:
        r = client.post("/api/v1/runs", files={"file": ("exact.uff", fh)}, data=META,
                        headers=auth(keys["uploader"]))
    assert r.status_code == 201 and "read_leniently" not in r.json()["flags"], r.text


@SQLITE_ONLY
@pytest.mark.parametrize("method, path, allow", [
    ("OPTIONS", "/api/v1/predictions", "GET, POST"),
    ("PATCH", "/api/v1/predictions", "GET, POST"),
    ("OPTIONS", "/api/v1/runs/1/exclusion", "DELETE, POST"),
    ("OPTIONS", "/api/v1/schedules/bench-uav", "GET, PUT"),
    ("TRACE", "/api/v1/gears", "GET, POST"),
    ("OPTIONS", "/api/v1/jobs/1/cancel", "POST"),
    ("GET", "/api/v1/runs/inspect", "POST"),   # a path of its own, not run id "inspect"
    ("DELETE", "/api/v1/runs/inspect", "POST"),
])
def test_a_405_lists_every_method_of_the_path(client, method, path, allow):
    r = client.request(method, path)
    assert r.status_code == 405, (r.status_code, r.text)
    assert r.headers["Allow"] == allow
    err = r.json()["error"]
    assert err["code"] == "method_not_allowed" and allow in err["message"]


@SQLITE_ONLY
def test_the_allow_header_matches_the_document(client):
    """Every path of the document: an undeclared method answers 405 with exactly the documented methods."""
    spec = client.get("/openapi.json").json()
    for template, ops in spec["paths"].items():
        path = template.replace("{run_id}", "1").replace("{number}", "1").replace("{calibration_id}", "1") \
            .replace("{job_id}", "1").replace("{version}", "1").replace("{name}", "bench-uav") \
            .replace("{gear}", "bench-uav")
        r = client.options(path)
        assert r.status_code == 405, (path, r.status_code)
        assert r.headers["Allow"] == ", ".join(sorted(m.upper() for m in ops)), path


@SQLITE_ONLY
def test_reads_are_documented_as_needing_no_key(make_app):
    with TestClient(make_app()) as c:
        spec = c.get("/openapi.json").json()
        assert "reads need none" in spec["info"]["description"]
        reads = writes = 0
        for path, ops in spec["paths"].items():
            for method, op in ops.items():
                security = op.get("security")
                if security is None:  # /health, /ping: no key at all
                    continue
                if method == "get" or (method, path) == ("post", "/api/v1/predictions"):
                    assert {} in security, (method, path)
                    reads += 1
                else:
                    assert {} not in security, (method, path)
                    writes += 1
                    # and the route really refuses a missing key
        assert reads >= 15 and writes >= 8
        assert c.get("/api/v1/runs").status_code == 200
        assert c.post("/api/v1/jobs/1/cancel").status_code == 401
    with TestClient(make_app(read_requires_key=True)) as c:
        spec = c.get("/openapi.json").json()
        assert "reads need one too" in spec["info"]["description"]
        assert all({} not in op.get("security", []) for ops in spec["paths"].values() for op in ops.values())
        assert c.get("/api/v1/runs").status_code == 401
