"""REST API runs and health, on SQLite and PostgreSQL: upload -> features, duplicates, every bad upload -> its
4xx and an unchanged database, concurrent uploads through a real server, listing, spectrum, samples."""

from __future__ import annotations

import io
import select
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import timedelta

import httpx
import numpy as np
import pytest
from sqlalchemy.orm import Session

from service import tables
from service.ingest import load_samples
from tests.service.api_support import FS, MAX_UPLOAD, META, LiveServer, auth
from tests.service.conftest import row_counts
from tests.service.records import dataset, write_58b_with, write_uff

RUNS = "/api/v1/runs"


def upload(client, path, key, meta=None, name=None, **kw):
    with open(path, "rb") as fh:
        return client.post(RUNS, files={"file": (name or path.name, fh)}, data=meta if meta is not None else META,
                           headers=auth(key), **kw)


def error_of(response) -> dict:
    body = response.json()
    assert set(body) == {"error"}, body
    assert {"code", "message", "field"} <= set(body["error"]), body
    return body["error"]


# ----------------------------------------------------------------------------------------------- upload


def test_upload_58b_gives_features(client, keys, records, engine):
    r = upload(client, records.uff58b(), keys["uploader"])
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["created"] is True
    assert r.headers["location"] == f"{RUNS}/{body['run_id']}"
    assert body["gear"] == "bench-uav" and body["strut_outer_length"] == 0.17 and body["speed"] == 10.0
    assert body["source_format"] == "uff58b" and body["n_samples"] == int(FS * 35) and body["sampling_rate"] == FS
    f = body["features"]
    assert 8.0 < f["frequency_hz"] < 13.0 and f["frequency_std"] > 0 and f["amplitude"] > 0
    assert isinstance(body["flags"], list)
    got = client.get(r.headers["location"])
    assert got.status_code == 200 and got.json()["features"] == f
    assert row_counts(engine) == {"features": 1, "raw_samples": 1, "runs": 1, "gears": 1}


def test_upload_csv_in_mm_per_s_and_bearer_key(client, keys, records):
    meta = {**META, "label": "H1-V10", "operator": "rig 2", "notes": "first try", "start_time": "2025-03-01T10:15:00Z"}
    with open(records.csv(unit="mm/s"), "rb") as fh:
        r = client.post(RUNS, files={"file": ("run.csv", fh, "text/csv")}, data=meta,
                        headers={"Authorization": f"Bearer {keys['admin']}"})
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["unit"] == "mm/s" and body["si_scale"] == pytest.approx(1e-3) and body["source_format"] == "csv"
    assert body["label"] == "H1-V10" and body["operator"] == "rig 2"
    assert body["start_time"].startswith("2025-03-01T10:15")


def test_duplicate_upload_returns_the_existing_run(client, keys, records, engine):
    first = upload(client, records.uff58b(), keys["uploader"])
    before = row_counts(engine)
    again = upload(client, records.uff58b(), keys["uploader"], name="renamed.uff",
                   meta={**META, "notes": "descriptive fields do not make a new run"})
    assert first.status_code == 201 and again.status_code == 200, again.text
    assert again.json()["run_id"] == first.json()["run_id"] and again.json()["created"] is False
    assert again.headers["location"] == first.headers["location"]
    assert row_counts(engine) == before
    other = upload(client, records.uff58b(), keys["uploader"], meta={**META, "speed": "12.5"})
    assert other.status_code == 201 and other.json()["run_id"] != first.json()["run_id"]


def _bad_cases(records, tmp):
    good = records.uff58b().read_bytes()
    v = records.samples
    psd = write_uff(tmp / "psd.uff", [dataset(np.abs(v[:4000]), FS, func_type=9, spec_type=11)]).read_bytes()
    nan = write_58b_with(tmp / "nan.uff", v, 500, np.nan, fs=FS).read_bytes()
    short = records.__class__(v[: 10 * FS], tmp).uff58b("short.uff").read_bytes()
    rng = np.random.default_rng(3)
    return [
        # name, file name, bytes, form fields, status, error code, field
        ("empty", "run.uff", b"", META, 422, "empty", "file"),
        ("corrupt", "run.uff", good[: len(good) // 2], META, 422, None, "file"),
        ("garbage uff", "run.uff", b"hello\x00\x01\x02 world" * 10, META, 422, None, "file"),
        ("a PSD dataset", "psd.uff", psd, META, 422, "not_time_response", "file"),
        ("NaN sample", "nan.uff", nan, META, 422, "non_finite", "file"),
        ("too short", "short.uff", short, META, 422, "too_short", "file"),
        ("unknown format", "run.bin", rng.bytes(5000), META, 415, "unsupported_format", "file"),
        ("over the size limit", "big.uff", rng.bytes(MAX_UPLOAD + 1), META, 413, "too_large", "file"),
        ("missing speed", "run.uff", good, {k: v for k, v in META.items() if k != "speed"}, 422, "missing", "speed"),
        ("missing gear", "run.uff", good, {k: v for k, v in META.items() if k != "gear"}, 422, "missing", "gear"),
        ("negative speed", "run.uff", good, {**META, "speed": "-1"}, 422, "speed", "speed"),
        ("speed not a number", "run.uff", good, {**META, "speed": "fast"}, 422, "speed", "speed"),
        ("NaN strut length", "run.uff", good, {**META, "strut_outer_length": "nan"}, 422, "strut_outer_length",
         "strut_outer_length"),
        ("record not an integer", "run.uff", good, {**META, "record": "first"}, 422, "record", "record"),
        ("bad start time", "run.uff", good, {**META, "start_time": "yesterday"}, 422, "start_time", "start_time"),
        ("unknown gear", "run.uff", good, {**META, "gear": "no-such-gear"}, 422, "unknown_gear", "gear"),
        ("gear as a path", "run.uff", good, {**META, "gear": "../data/gears/bench-uav.toml"}, 422, "unknown_gear",
         "gear"),
        ("unknown field", "run.uff", good, {**META, "colour": "red"}, 422, "unknown_field", "colour"),
    ]


def test_each_bad_upload_is_refused_and_changes_nothing(client, keys, records, engine, tmp_path):
    assert upload(client, records.uff58b(), keys["uploader"]).status_code == 201  # non-empty tables
    before = row_counts(engine)
    failures = []
    for name, fname, content, meta, status, code, field in _bad_cases(records, tmp_path):
        r = client.post(RUNS, files={"file": (fname, content)}, data=meta, headers=auth(keys["uploader"]))
        err = error_of(r)
        if r.status_code != status or (code and err["code"] != code) or err["field"] != field:
            failures.append(f"{name}: {r.status_code} {err}")
        assert err["message"], name
        if row_counts(engine) != before:
            failures.append(f"{name}: the database changed")
    assert not failures, "\n".join(failures)


def test_malformed_requests_are_4xx(client, keys, records, engine):
    before = row_counts(engine)
    h = auth(keys["uploader"])
    cases = [
        ("no file", dict(files={k: (None, v) for k, v in META.items()}), 422, "missing", "file"),
        ("JSON body", dict(json={"gear": "bench-uav"}), 415, "unsupported_media_type", "Content-Type"),
        ("two files", dict(files=[("file", ("a.uff", b"x")), ("file", ("b.uff", b"y"))], data=META), 422,
         "invalid_request", "file"),
    ]
    for name, kwargs, status, code, field in cases:
        r = client.post(RUNS, headers=h, **kwargs)
        err = error_of(r)
        assert (r.status_code, err["code"], err["field"]) == (status, code, field), (name, r.text)
    # a body cut off before the closing boundary (an interrupted upload)
    body = (b"--XyZ\r\nContent-Disposition: form-data; name=\"gear\"\r\n\r\nbench-uav\r\n--XyZ\r\n"
            b"Content-Disposition: form-data; name=\"file\"; filename=\"run.uff\"\r\n\r\n" + b"0" * 1000)
    r = client.post(RUNS, content=body, headers={**h, "Content-Type": "multipart/form-data; boundary=XyZ"})
    assert r.status_code == 400 and error_of(r)["code"] == "bad_request", r.text
    r = client.post(RUNS, content=b"x", headers={**h, "Content-Type": "multipart/form-data"})
    assert r.status_code == 400, r.text
    assert row_counts(engine) == before


def test_over_limit_stream_without_content_length_is_cut_short(make_app, keys):
    """A chunked upload (no Content-Length) gets 413 while it is still being sent: the client sends 3x the
    limit and stops without ending the body; the reply must come all the same."""
    app = make_app()
    with LiveServer(app) as server:
        sock = socket.create_connection(("127.0.0.1", server.port), timeout=10)
        head = (f"POST {RUNS} HTTP/1.1\r\nHost: 127.0.0.1\r\nX-API-Key: {keys['uploader']}\r\n"
                "Content-Type: multipart/form-data; boundary=XyZ\r\nTransfer-Encoding: chunked\r\n\r\n").encode()
        sock.sendall(head)

        def chunk(data: bytes) -> bytes:
            return f"{len(data):x}\r\n".encode() + data + b"\r\n"

        sock.sendall(chunk(b"--XyZ\r\nContent-Disposition: form-data; name=\"file\"; filename=\"big.uff\"\r\n\r\n"))
        sent, reply = 0, b""
        block = b"\0" * 65536
        while sent < 3 * MAX_UPLOAD and not reply:  # then stop, without the body's end
            try:
                sock.sendall(chunk(block))
                sent += len(block)
            except OSError:
                break
            if select.select([sock], [], [], 0)[0]:
                reply = sock.recv(65536)
        sock.settimeout(10)
        while True:
            head, sep, body = reply.partition(b"\r\n\r\n")
            length = next((int(line.split(b":")[1]) for line in head.split(b"\r\n")
                           if line.lower().startswith(b"content-length:")), None)
            if sep and length is not None and len(body) >= length:
                break
            more = sock.recv(65536)
            if not more:
                break
            reply += more
        sock.close()
    assert reply.startswith(b"HTTP/1.1 413"), reply[:200]
    assert b"too_large" in reply
    # The body was never finished (no closing boundary, no last chunk): the server answered while reading it.
    assert sent <= 3 * MAX_UPLOAD


# ----------------------------------------------------------------------------------------------- concurrency


def _post_all(url, key, paths, metas):
    barrier = threading.Barrier(len(paths), timeout=60)

    def one(args):
        path, meta = args
        with httpx.Client(base_url=url, timeout=120) as c:
            content = path.read_bytes()
            barrier.wait()
            return c.post(RUNS, files={"file": (path.name, content)}, data=meta, headers=auth(key))

    with ThreadPoolExecutor(len(paths)) as pool:
        return list(pool.map(one, zip(paths, metas, strict=True)))


def test_32_concurrent_uploads(live_server, keys, records, engine):
    paths = [records.uff58b(f"c{i}.uff", scale=1 + 1e-3 * i) for i in range(32)]
    t0 = time.perf_counter()
    responses = _post_all(live_server.url, keys["uploader"], paths, [META] * 32)
    wall = time.perf_counter() - t0
    assert [r.status_code for r in responses] == [201] * 32, [r.text for r in responses if r.status_code != 201]
    ids = [r.json()["run_id"] for r in responses]
    assert len(set(ids)) == 32
    assert row_counts(engine) == {"features": 32, "raw_samples": 32, "runs": 32, "gears": 1}
    print(f"32 concurrent uploads on {engine.dialect.name}: {wall:.2f} s")


def test_32_concurrent_uploads_with_8_duplicates(live_server, keys, records, engine):
    distinct = [records.uff58b(f"d{i}.uff", scale=1 + 1e-3 * i) for i in range(24)]
    paths = distinct + distinct[:8]  # eight uploads race an identical one
    metas = [META] * 32
    responses = _post_all(live_server.url, keys["uploader"], paths, metas)
    assert all(r.status_code in (200, 201) for r in responses), [r.text for r in responses if r.status_code >= 300]
    by_file: dict[str, set[int]] = {}
    for path, r in zip(paths, responses, strict=True):
        by_file.setdefault(path.name, set()).add(r.json()["run_id"])
    assert all(len(ids) == 1 for ids in by_file.values())  # each file one run, whoever won
    assert sum(r.status_code == 201 for r in responses) == 24
    assert sum(r.status_code == 200 for r in responses) == 8
    assert row_counts(engine) == {"features": 24, "raw_samples": 24, "runs": 24, "gears": 1}


# ----------------------------------------------------------------------------------------------- reads


@pytest.fixture
def three_runs(client, keys, records):
    ids = []
    for length, speed in ((0.12, 5.0), (0.14, 10.0), (0.16, 20.0)):  # inside the envelope 0.11..0.17 m
        r = upload(client, records.uff58b(), keys["uploader"],
                   meta={**META, "strut_outer_length": str(length), "speed": str(speed)})
        assert r.status_code == 201, r.text
        ids.append(r.json()["run_id"])
    return ids


def test_list_filters_and_pagination(client, three_runs):
    a, b, c = three_runs

    def ids(**params):
        r = client.get(RUNS, params=params)
        assert r.status_code == 200, r.text
        body = r.json()
        return body["total"], [x["run_id"] for x in body["items"]]

    assert ids() == (3, [a, b, c])
    assert ids(gear="bench-uav") == (3, [a, b, c])
    assert ids(gear="paper-nlg") == (0, [])
    assert ids(strut_outer_length=0.14) == (1, [b])
    assert ids(strut_length=0.14) == (1, [b])  # the deprecated name, for one release
    assert ids(strut_outer_length=0.1402, strut_outer_length_tol=0.0001) == (0, [])
    assert ids(strut_outer_length_min=0.13) == (2, [b, c])
    assert ids(strut_outer_length_min=0.12, strut_outer_length_max=0.14) == (2, [a, b])
    assert ids(speed_min=6, speed_max=25) == (2, [b, c])
    assert ids(limit=2) == (3, [a, b])
    assert ids(limit=2, offset=2) == (3, [c])
    page = client.get(RUNS, params={"limit": 1, "offset": 1}).json()
    assert (page["limit"], page["offset"]) == (1, 1)
    for bad in ({"limit": 0}, {"limit": 5000}, {"offset": -1}, {"speed_min": "nan"}, {"strut_outer_length": "x"}):
        r = client.get(RUNS, params=bad)
        assert r.status_code == 422 and error_of(r)["field"] == next(iter(bad)), (bad, r.text)


def test_absurd_load_is_refused_with_field_and_range(client, keys, records):
    """``load=1e300`` is refused: accepted, it would break every calibration of the gear."""
    r = upload(client, records.uff58b(), keys["uploader"], meta={**META, "load": "1e300"})
    assert r.status_code == 422, r.text
    err = error_of(r)
    assert err["field"] == "load" and "range [0.1, 1e+07]" in err["message"]
    r = upload(client, records.uff58b(), keys["uploader"], meta={**META, "load": "5e5"})  # over the gear's envelope
    assert r.status_code == 422 and error_of(r)["field"] == "load" and "envelope" in error_of(r)["message"], r.text
    assert client.get(RUNS).json()["total"] == 0


def test_unknown_run_is_404(client):
    for path in (f"{RUNS}/999", f"{RUNS}/999/spectrum", f"{RUNS}/999/samples"):
        r = client.get(path)
        assert r.status_code == 404 and error_of(r) == {"code": "not_found", "message": "run 999 not found",
                                                        "field": "run_id"}
    assert client.get(f"{RUNS}/0").status_code == 422
    assert client.get(f"{RUNS}/abc").status_code == 422
    assert client.get("/api/v1/nothing").status_code == 404


def test_spectrum_json_and_png(client, keys, records):
    run = upload(client, records.uff58b(), keys["uploader"]).json()
    r = client.get(f"{RUNS}/{run['run_id']}/spectrum")
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    body = r.json()
    assert body["features"] == run["features"]
    freq, psd = np.array(body["psd"]["frequency"]), np.array(body["psd"]["psd"])
    assert freq.size == psd.size > 100 and np.all(np.diff(freq) > 0) and np.all(psd >= 0)
    assert 0.05 <= freq[0] and freq[-1] <= 60.5
    assert abs(freq[np.argmax(psd)] - body["features"]["frequency_hz"]) < 1.0
    for kwargs in ({"params": {"format": "png"}}, {"headers": {"Accept": "image/png"}}):
        png = client.get(f"{RUNS}/{run['run_id']}/spectrum", **kwargs)
        assert png.status_code == 200 and png.headers["content-type"] == "image/png"
        assert png.content[:8] == b"\x89PNG\r\n\x1a\n" and len(png.content) > 10_000
    assert client.get(f"{RUNS}/{run['run_id']}/spectrum", params={"format": "gif"}).status_code == 422


@pytest.mark.parametrize("kind", ["uff58b", "csv"])
def test_samples_round_trip_exactly(client, keys, records, engine, kind):
    path = records.uff58b() if kind == "uff58b" else records.csv(unit="mm/s")
    run = upload(client, path, keys["uploader"]).json()
    rid = run["run_id"]
    with Session(engine) as s:
        stored, _ = load_samples(s, rid)
    r = client.get(f"{RUNS}/{rid}/samples", params={"format": "csv"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert "attachment" in r.headers["content-disposition"] and ".csv" in r.headers["content-disposition"]
    header, _, _ = r.text.partition("\n")
    assert header == f"time [s],velocity [{run['unit']}]"
    table = np.loadtxt(io.StringIO(r.text), delimiter=",", skiprows=1)
    assert np.array_equal(table[:, 1], stored)
    assert np.allclose(table[:, 0], np.arange(stored.size) / FS, rtol=0, atol=1e-9)
    n = client.get(f"{RUNS}/{rid}/samples", params={"format": "npy"})
    assert n.status_code == 200 and n.headers["content-type"] == "application/octet-stream"
    assert 'filename="run-' in n.headers["content-disposition"] and ".npy" in n.headers["content-disposition"]
    arr = np.load(io.BytesIO(n.content), allow_pickle=False)
    assert arr.dtype == stored.dtype and np.array_equal(arr, stored)
    if kind == "uff58b":
        assert np.array_equal(arr, records.samples)  # lossless from file to download


# ----------------------------------------------------------------------------------------------- health


def test_health_on_a_migrated_database(client, engine, backend):
    if backend == "postgresql":  # a worker heartbeat is needed there
        r = client.get("/health")
        assert r.status_code == 503 and r.json()["checks"]["worker"]["ok"] is False
        with Session(engine) as s, s.begin():
            s.merge(tables.Worker(name="test-worker", seen_at=tables.utcnow()))
    for path in ("/health", "/api/v1/health"):
        r = client.get(path)
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["status"] == "ok" and all(c["ok"] for c in body["checks"].values())
        assert body["revision"] == body["head"]
        assert body["jobs"] == ("in-process" if backend == "sqlite" else "worker")
    if backend == "postgresql":
        with Session(engine) as s, s.begin():
            s.merge(tables.Worker(name="test-worker", seen_at=tables.utcnow() - timedelta(seconds=600)))
        assert client.get("/health").status_code == 503
        with Session(engine) as s, s.begin():
            s.query(tables.Worker).delete()


def test_health_on_an_unmigrated_database(empty_db_url, api_settings):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.db import make_engine

    settings = api_settings.model_copy(update={"database_url": empty_db_url})
    engine = make_engine(empty_db_url)
    try:
        # Without the lifespan: the job machinery's start-up is not what is tested here.
        r = TestClient(create_app(settings, engine=engine)).get("/health")
    finally:
        engine.dispose()
    assert r.status_code == 503
    body = r.json()
    assert body["status"] == "unhealthy" and body["checks"]["database"]["ok"] is True
    assert body["checks"]["migrations"]["ok"] is False and body["revision"] is None
