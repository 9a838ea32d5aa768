"""A corpus of malformed requests (over 300 cases), against the in-process app on SQLite and PostgreSQL: every case
is a 4xx with the JSON error body naming the field at fault, or a documented acceptance; none is a 5xx.

Families: a NUL character in a filter (API and dashboard), upload metadata (every condition field, the start
time, the gear name, the channel mapping, unknown, repeated and missing fields), upload files (empty, garbage,
truncated, NaN, the wrong content type), gear files (not TOML, nested past the parser, every key out of range or
of the wrong type, unknown keys, the nominal condition breaking the tyre law, too large), predictions and
stability maps at extreme or malformed conditions (with and without extrapolation), batch predictions, ids past
the columns on every id route of the API and the dashboard, list paging, calibration requests, schedules, job
cancels, keys and roles, undeclared methods; and a 58b header whose byte count disagrees with its values (the
documented lenient read).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from fastapi.testclient import TestClient

from calibration.gear import GEAR_DIR
from tests.service.api_support import META
from tests.web.test_session import sign_in

BENCH = (GEAR_DIR / "bench-uav.toml").read_text()
BAD_IDS = ["0", "-1", "2147483648", "9223372036854775808", "1" + "0" * 30, "abc", "1.5", "1e3"]
#: Gear-file values inside the key's documented range (calibration.gear.SCHEMA): e in [-5, 5] m (a negative
#: trail is a geometry), masses, the wheel's spin inertia and the dampings from 0 inclusive (5e-324 is 0 to
#: every computation): stored, as documented.
DOCUMENTED_GEAR_VALUES = {("e", "-1.0"), *((k, "5e-324") for k in ("m_low", "m_tube", "I_w", "C_theta", "C_phi"))}
PREDICT = {"gear": "bench-uav", "calibration": "nominal", "strut_outer_length": "0.17", "speed": "10"}


@dataclass
class Case:
    """One malformed request and what must come back."""

    family: str
    name: str
    method: str
    path: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    key: str | None = "admin"  # the role whose key is sent (None: no key)
    field: str | None = None  # the field the error must name (prefix match); None: any named field
    status: int | None = None  # the exact status, when it matters
    accept: Callable[[Any], bool] | None = None  # a documented acceptance instead of a refusal
    unnamed: bool = False  # an error with no request field to name (405, 401 without a key names X-API-Key)


def _upload(family: str, name: str, data: dict[str, str], *, file: tuple[str, bytes] | None = ("run.uff", b""),
            fld: str | None = None, **kw: Any) -> Case:
    files = {"file": file} if file is not None else None
    return Case(family, name, "POST", "/api/v1/runs", {"data": data, **({"files": files} if files else {})},
                key="uploader", field=fld, **kw)


def _gear_with(key: str, value: str) -> bytes:
    lines = BENCH.splitlines()
    for i, line in enumerate(lines):
        if line.startswith(f"{key} ") or line.startswith(f"{key}="):
            lines[i] = f"{key} = {value}"
            return ("\n".join(lines) + "\n").encode()
    raise AssertionError(key)


def build_cases(uff: bytes) -> list[Case]:
    cases: list[Case] = []
    up = lambda name, data, **kw: cases.append(_upload("upload", name, data, file=("run.uff", uff), **kw))  # noqa: E731

    # ---- upload metadata: every condition field, out of range or not a number
    bad_numbers = ["-1", "nan", "inf", "-inf", "1e300", "abc", "5e-324", "1e999"]
    for name in ("strut_outer_length", "speed", "load", "p_L", "p_R", "z_m", "rim_radius", "mains_frequency"):
        for value in bad_numbers:
            up(f"{name}={value}", {**META, name: value}, fld=name)
    for value in ("0001-01-01T00:00:00+14:00", "9999-12-31T00:00:00", "1970-01-01T00:00:00", "not a date",
                  "2026-13-45T00:00:00", "1e300"):
        up(f"start_time={value}", {**META, "start_time": value}, fld="start_time")
    for value in ("", "../etc/passwd", "no-such-gear", "a\x00b", "x" * 300, "bench uav", "\U0001f4a5"):
        up(f"gear={value[:20]!r}", {**META, "gear": value}, fld="gear")
    mapping = [{"record": 1, "role": "lateral", "position": 0.08}]
    for name, channels in [
        ("empty list", "[]"), ("object", "{}"), ("not JSON", "abc"), ("a number", "3"),
        ("record true", json.dumps([{**mapping[0], "record": True}])),
        ("record 0", json.dumps([{**mapping[0], "record": 0}])),
        ("record 99", json.dumps([{**mapping[0], "record": 99}])),
        ("record 2**63", json.dumps([{**mapping[0], "record": 2**63}])),
        ("record string", json.dumps([{**mapping[0], "record": "1"}])),
        ("record and point", json.dumps([{**mapping[0], "point": 1}])),
        ("role sideways", json.dumps([{**mapping[0], "role": "sideways"}])),
        ("lateral 1e300", json.dumps([{**mapping[0], "position": 1e300}])),
        ("lateral -1", json.dumps([{**mapping[0], "position": -1}])),
        ("lateral 60 m", json.dumps([{**mapping[0], "position": 60}])),
        ("torsion 1e300", json.dumps([{"record": 1, "role": "torsion", "position": 1e300}])),
        ("torsion 60 m", json.dumps([{"record": 1, "role": "torsion", "position": 60}])),
        ("position string", json.dumps([{**mapping[0], "position": "0.08"}])),
        ("position NaN", '[{"record": 1, "role": "lateral", "position": NaN}]'),
        ("position Infinity", '[{"record": 1, "role": "lateral", "position": Infinity}]'),
        ("no role", json.dumps([{"record": 1, "position": 0.08}])),
        ("unknown key", json.dumps([{**mapping[0], "colour": "red"}])),
        ("duplicate record", json.dumps(mapping * 2)),
        ("nested 30k", "[" * 30000 + "]" * 30000),
        ("nested 1k objects", '{"a":' * 1000 + "1" + "}" * 1000),
        ("10k channels", json.dumps([{"record": i + 1, "role": "other"} for i in range(10000)])),
    ]:
        up(f"channels {name}", {**META, "channels": channels}, fld="channels")
    up("unknown field", {**META, "colour": "red"}, fld="colour")
    for name in ("gear", "speed", "strut_outer_length"):
        up(f"missing {name}", {k: v for k, v in META.items() if k != name}, fld=name)
    for name in ("gear", "speed"):
        parts = [("file", ("run.uff", uff)), *((k, (None, v)) for k, v in META.items()), (name, (None, META[name]))]
        cases.append(Case("upload", f"repeated {name}", "POST", "/api/v1/runs", {"files": parts}, key="uploader",
                          field=name))
    up("channels null (documented: None counts as not given)", {**META, "channels": "null"}, status=201,
       accept=lambda r: r.json()["channel_rule"] == "single")

    # ---- upload files
    fam = "upload file"
    for name, content in [("empty", b""), ("garbage", bytes(range(256)) * 64), ("text", b"hello world\n" * 50),
                          ("truncated UFF", uff[: len(uff) // 2]), ("UFF without its end", uff[:-8]),
                          ("one CSV column", b"velocity\n1\n2\n3\n"), ("CSV of words", b"t,v\na,b\nc,d\n"),
                          ("CSV with NaN", b"t,v\n" + b"".join(f"{i / 1000},nan\n".encode() for i in range(3000))),
                          ("CSV unevenly spaced", b"t,v\n0,1\n0.001,2\n0.005,3\n0.006,4\n"),
                          ("a UFF dataset 15 only",
                           b"    -1\n    15\n         1         0         0        11  0.0000E+00  0.0000E+00  "
                           b"0.0000E+00\n    -1\n")]:
        cases.append(_upload(fam, name, META, file=("run.uff", content), fld="file"))
    cases.append(Case(fam, "no file", "POST", "/api/v1/runs", {"files": [(k, (None, v)) for k, v in META.items()]},
                      key="uploader", field="file"))
    cases.append(Case(fam, "JSON body", "POST", "/api/v1/runs", {"json": META}, key="uploader", field="Content-Type"))
    cases.append(Case(fam, "form without multipart", "POST", "/api/v1/runs", {"data": META}, key="uploader",
                      field="Content-Type"))

    # ---- gear files
    fam = "gear file"
    toml = {"Content-Type": "application/toml"}

    def gear(name: str, body: bytes, fld: str | None = None, **kw: Any) -> None:
        cases.append(Case(fam, name, "POST", "/api/v1/gears", {"content": body, "headers": toml}, key="uploader",
                          field=fld, **kw))

    gear("empty (the first missing key)", b"", "name")
    gear("half a file (the first missing key)", BENCH[: len(BENCH) // 3].encode(), "I_phi")
    for name, body in [("not TOML", b"[[[\n"), ("binary", bytes(range(256))),
                       ("a table cut off", BENCH[: len(BENCH) // 3].encode() + b"\n[geo"),
                       ("not UTF-8", b"\xff\xfe name = 1"),
                       ("nested array 1000", b"x = " + b"[" * 1000 + b"]" * 1000),
                       ("nested table 1000", b"x = " + b"{a = " * 1000 + b"1" + b"}" * 1000)]:
        gear(name, body, "file")
    for key in ("e", "H", "R", "D", "I_theta", "m_low", "m_tube", "I_w", "C_theta", "C_phi", "k_v", "w", "L1",
                "load", "E", "G"):
        for value in ("nan", "inf", "-1.0", "1e300", "5e-324", '"abc"', "[1, 2]", "true"):
            if (key, value) in DOCUMENTED_GEAR_VALUES:  # inside the key's documented range: stored
                gear(f"{key} = {value} (documented range)", _gear_with(key, value), status=201,
                     accept=lambda r: r.json()["created"] is True)
                continue
            gear(f"{key} = {value}", _gear_with(key, value), key)
    gear("load past the tyre law", _gear_with("load", "1.0e6"), "load")
    gear("I_theta 1e-300", _gear_with("I_theta", "1e-300"), "I_theta")
    gear("unknown key", BENCH.replace("[geometry]\n", "[geometry]\ncolour = 3\n", 1).encode(), "colour")
    gear("unknown section", (BENCH + "\n[extras]\nx = 1\n").encode(), "extras")
    gear("variant unknown", BENCH.replace('variant = "paper"', 'variant = "magic"', 1).encode(), "variant")
    gear("envelope reversed", BENCH.replace("strut_outer_length = [0.11, 0.17]", "strut_outer_length = [0.17, 0.11]",
                                            1).encode(), "strut_outer_length")
    gear("name with a slash", BENCH.replace('name = "bench-uav"', 'name = "../x"', 1).encode(), "name")
    gear("too large", b"# " + b"x" * (256 * 1024 + 10), "file")
    cases.append(Case(fam, "wrong content type", "POST", "/api/v1/gears",
                      {"content": BENCH.encode(), "headers": {"Content-Type": "image/png"}}, key="uploader",
                      field="Content-Type"))

    # ---- predictions and maps at extreme or malformed conditions
    fam = "prediction"
    for name in ("strut_outer_length", "speed", "load", "p_L", "p_R"):
        for value in ("5e-324", "1e300", "-1", "nan", "inf", "abc", "0"):
            for extrapolate in ("false", "true"):
                cases.append(Case(fam, f"{name}={value} extrapolate={extrapolate}", "GET", "/api/v1/predictions",
                                  {"params": {**PREDICT, name: value, "extrapolate": extrapolate,
                                              "features": "true"}}, key=None, field=name))
    for value in ("a\x00b", "no-such-gear", "", "x" * 300, "../bench-uav"):
        cases.append(Case(fam, f"gear={value[:12]!r}", "GET", "/api/v1/predictions",
                          {"params": {**PREDICT, "gear": value}}, key=None, field="gear"))
    for value in ("0", "-1", "2147483648", "9223372036854775808", "abc", "1.5"):
        cases.append(Case(fam, f"calibration={value}", "GET", "/api/v1/predictions",
                          {"params": {**PREDICT, "calibration": value}}, key=None, field="calibration"))
    cases.append(Case(fam, "calibration=latest of a gear without one", "GET", "/api/v1/predictions",
                      {"params": {**PREDICT, "calibration": "latest"}}, key=None, field="gear"))
    cases.append(Case(fam, "speed twice", "GET", "/api/v1/predictions?gear=bench-uav&calibration=nominal&"
                      "strut_outer_length=0.17&speed=10&speed=12", key=None, field="speed"))
    for name, value in (("features", "maybe"), ("extrapolate", "2")):
        cases.append(Case(fam, f"{name}={value}", "GET", "/api/v1/predictions",
                          {"params": {**PREDICT, name: value}}, key=None, field=name))
    fam = "stability map"
    base_map = {"gear": "bench-uav", "calibration": "nominal", "x": "speed:5:20", "y": "load:20:200", "nx": "5",
                "ny": "5"}
    for axis in ("x", "y"):
        for value in ("speed", "speed:5", "speed:a:b", "speed:20:5", "nope:1:2", "speed:5:20:1", "speed:nan:20",
                      "speed:5:inf", "speed:5:5", ":::", ""):
            cases.append(Case(fam, f"{axis}={value!r}", "GET", "/api/v1/stability-map",
                              {"params": {**base_map, axis: value}}, key=None, field=axis))
    for name in ("nx", "ny"):
        for value in ("0", "1", "-1", "1000000000", "abc", "2.5"):
            cases.append(Case(fam, f"{name}={value}", "GET", "/api/v1/stability-map",
                              {"params": {**base_map, name: value}}, key=None, field=name))
    cases.append(Case(fam, "same axis twice", "GET", "/api/v1/stability-map",
                      {"params": {**base_map, "y": "speed:5:20"}}, key=None, field="y"))
    cases.append(Case(fam, "grid over the limit", "GET", "/api/v1/stability-map",
                      {"params": {**base_map, "nx": "500", "ny": "500"}}, key=None))
    for name, params, fld in [
        ("I_theta 1e-300 extrapolated", {**base_map, "y": "I_theta:1e-300:1e-299", "nx": "21", "ny": "21",
                                         "extrapolate": "true"}, "y"),
        ("paper gear at 1e8 N", {"gear": "paper-nlg", "calibration": "nominal", "x": "speed:0.001:1000",
                                 "y": "load:1:1e8", "strut_outer_length": "1.688", "nx": "21", "ny": "21",
                                 "extrapolate": "true"}, None),
        ("speed 5e-324 extrapolated", {**base_map, "x": "speed:5e-324:1e-300", "extrapolate": "true"}, "x"),
    ]:
        cases.append(Case(fam, name, "GET", "/api/v1/stability-map", {"params": params}, key=None, field=fld))
    fam = "batch prediction"
    cond = {"strut_outer_length": 0.17, "speed": 10.0}
    for name, kw, fld in [
        ("not JSON", {"content": b"{", "headers": {"Content-Type": "application/json"}}, "body"),
        ("a list", {"json": [cond]}, "body"),
        ("no conditions", {"json": {"gear": "bench-uav", "calibration": "nominal", "conditions": []}}, "conditions"),
        ("201 conditions", {"json": {"gear": "bench-uav", "calibration": "nominal", "conditions": [cond] * 201}},
         "conditions"),
        ("speed a string", {"json": {"gear": "bench-uav", "calibration": "nominal",
                                     "conditions": [{**cond, "speed": "fast"}]}}, "conditions.0.speed"),
        ("speed NaN", {"content": b'{"gear": "bench-uav", "calibration": "nominal", "conditions": '
                                  b'[{"strut_outer_length": 0.17, "speed": NaN}]}',
                       "headers": {"Content-Type": "application/json"}}, "conditions.0.speed"),
        ("speed 1e300", {"json": {"gear": "bench-uav", "calibration": "nominal",
                                  "conditions": [{**cond, "speed": 1e300}]}}, "conditions"),
        ("unknown key", {"json": {"gear": "bench-uav", "calibration": "nominal", "conditions": [cond],
                                  "colour": 1}}, "colour"),
        ("gear with NUL", {"json": {"gear": "a\x00b", "calibration": "nominal", "conditions": [cond]}}, "gear"),
        ("nested 5k", {"content": b'{"gear": ' + b"[" * 5000 + b"]" * 5000 + b"}",
                       "headers": {"Content-Type": "application/json"}}, None),
    ]:
        cases.append(Case(fam, name, "POST", "/api/v1/predictions", kw, key=None, field=fld))

    # ---- ids past the columns, on every id route
    fam = "ids"
    for template, param, method, key in [
        ("/api/v1/runs/{}", "run_id", "GET", None), ("/api/v1/runs/{}/spectrum", "run_id", "GET", None),
        ("/api/v1/runs/{}/samples", "run_id", "GET", None),
        ("/api/v1/runs/1/channels/{}/spectrum", "number", "GET", None),
        ("/api/v1/runs/1/channels/{}/samples", "number", "GET", None),
        ("/api/v1/calibrations/{}", "calibration_id", "GET", None),
        ("/api/v1/calibrations/{}/plot.png", "calibration_id", "GET", None),
        ("/api/v1/jobs/{}", "job_id", "GET", None), ("/api/v1/gears/bench-uav/versions/{}", "version", "GET", None),
        ("/api/v1/jobs/{}/cancel", "job_id", "POST", "admin"),
        ("/api/v1/gears/bench-uav/versions/{}", "version", "DELETE", "admin"),
        ("/api/v1/runs/{}/exclusion", "run_id", "POST", "admin"),
        ("/api/v1/runs/{}/exclusion", "run_id", "DELETE", "admin"),
    ]:
        for value in BAD_IDS:
            kw = {"json": {"reason": "corpus"}} if template.endswith("exclusion") and method == "POST" else {}
            cases.append(Case(fam, f"{method} {template.format(value)[:60]}", method, template.format(value), kw,
                              key=key, field=param, status=422))
    for value in ("2147483648", "9223372036854775808", "1" + "0" * 30, "0"):
        for page in ("/runs/{}", "/calibrations/{}", "/gears/bench-uav?version={}"):
            cases.append(Case("dashboard ids", page.format(value), "GET", page.format(value), key="web",
                              status=422, unnamed=True))

    # ---- list paging
    for path, top in (("/api/v1/runs", 1000), ("/api/v1/jobs", 500), ("/api/v1/calibrations", 500),
                      ("/api/v1/gears", 1000)):
        for name, value in (("limit", "0"), ("limit", "-1"), ("limit", str(top + 1)), ("limit", "abc"),
                            ("offset", "-1"), ("offset", "2147483648"), ("offset", "1.5")):
            cases.append(Case("paging", f"{path}?{name}={value}", "GET", path, {"params": {name: value}}, key=None,
                              field=name, status=422))

    # ---- a NUL character in a filter (PostgreSQL cannot compare such a text: it was a 500 there)
    for path, name in (("/api/v1/jobs", "gear"), ("/api/v1/runs", "gear"), ("/api/v1/calibrations", "gear"),
                       ("/api/v1/jobs", "status"), ("/api/v1/runs", "label")):
        cases.append(Case("nul", f"{path}?{name}=a%00b", "GET", f"{path}?{name}=a%00b", key=None, field=name,
                          status=422))
    for page in ("/runs?gear=a%00b", "/jobs?error_gear=a%00b", "/calibrations?x=%00"):
        cases.append(Case("nul", f"dashboard {page}", "GET", page, key="web", status=422, unnamed=True))

    # ---- calibration requests (refused before any job is queued)
    fam = "calibration"
    for name, body, fld in [
        ("empty", {}, "gear"), ("unknown gear", {"gear": "no-such-gear"}, "gear"),
        ("unknown parameter", {"gear": "bench-uav", "vary": ["colour"]}, "vary"),
        ("no parameter", {"gear": "bench-uav", "vary": []}, "vary"),
        ("unknown method", {"gear": "bench-uav", "method": "magic"}, "method"),
        ("unknown variant", {"gear": "bench-uav", "variant": "magic"}, "variant"),
        ("run 0", {"gear": "bench-uav", "runs": [0]}, "runs"),
        ("run 2**40", {"gear": "bench-uav", "runs": [2**40]}, "runs"),
        ("missing run", {"gear": "bench-uav", "runs": [999999]}, "runs"),
        ("posterior steps 1e6", {"gear": "bench-uav", "posterior": True, "posterior_steps": 10**6},
         "posterior_steps"),
        ("unknown key", {"gear": "bench-uav", "colour": 1}, "colour"),
        ("gear a number", {"gear": 3}, "gear"),
    ]:
        cases.append(Case(fam, name, "POST", "/api/v1/calibrations", {"json": body}, key="uploader", field=fld))
    cases.append(Case(fam, "not JSON", "POST", "/api/v1/calibrations",
                      {"content": b"gear=bench-uav", "headers": {"Content-Type": "application/json"}},
                      key="uploader", field="body"))

    # ---- schedules
    for value in ("", "* * *", "61 * * * *", "a b c d e", "* * * * * * *", "0 0 31 2 *"):
        cases.append(Case("schedule", f"cron={value!r}", "PUT", "/api/v1/schedules/bench-uav",
                          {"json": {"cron": value, "enabled": True}}, field="cron"))
    cases.append(Case("schedule", "enabled maybe", "PUT", "/api/v1/schedules/bench-uav",
                      {"json": {"cron": "0 3 * * *", "enabled": "maybe"}}, field="enabled"))
    cases.append(Case("schedule", "unknown gear", "PUT", "/api/v1/schedules/no-such-gear",
                      {"json": {"cron": "0 3 * * *", "enabled": True}}, field="gear"))

    # ---- jobs
    cases.append(Case("jobs", "cancel a job that is not there", "POST", "/api/v1/jobs/999999/cancel", field="job_id",
                      status=404))
    cases.append(Case("jobs", "cancel as a reader", "POST", "/api/v1/jobs/1/cancel", key="reader", status=403,
                      unnamed=True))

    # ---- keys and roles
    fam = "auth"
    cases.append(Case(fam, "upload without a key", "POST", "/api/v1/runs", {"data": META}, key=None,
                      field="X-API-Key", status=401))
    cases.append(Case(fam, "upload with an unknown key", "POST", "/api/v1/runs",
                      {"data": META, "headers": {"X-API-Key": "shm_" + "0" * 40}}, key=None, field="X-API-Key",
                      status=401))
    cases.append(Case(fam, "bearer garbage", "GET", "/api/v1/runs", {"headers": {"Authorization": "Bearer x y z"}},
                      key=None, field="X-API-Key", status=401))
    cases.append(Case(fam, "upload as a reader", "POST", "/api/v1/runs", {"data": META}, key="reader", status=403,
                      unnamed=True))
    cases.append(Case(fam, "gear as a reader", "POST", "/api/v1/gears", {"content": BENCH.encode(), "headers": toml},
                      key="reader", status=403, unnamed=True))
    cases.append(Case(fam, "delete a gear as an uploader", "DELETE", "/api/v1/gears/bench-uav/versions/1",
                      key="uploader", status=403, unnamed=True))

    # ---- undeclared methods
    for method, path in [("PUT", "/api/v1/runs"), ("PATCH", "/api/v1/runs/1"), ("DELETE", "/api/v1/predictions"),
                         ("OPTIONS", "/api/v1/gears"), ("TRACE", "/api/v1/stability-map"),
                         ("GET", "/api/v1/runs/inspect"), ("PUT", "/api/v1/jobs/1/cancel"),
                         ("POST", "/api/v1/schedules"), ("DELETE", "/api/v1/jobs/1"), ("PATCH", "/api/v1/gears")]:
        cases.append(Case("method", f"{method} {path}", method, path, status=405, unnamed=True))

    # ---- documented acceptance: a 58b header byte count that disagrees with the values is read, and says so
    for stated in (0, 16, 10**11):
        lines = uff.splitlines(keepends=True)
        head = lines[1][:-1]
        lines[1] = head[:31] + f"{stated:12d}".encode() + head[43:] + b"\n"
        cases.append(_upload("lenient read", f"byte count {stated}", {**META, "speed": f"{10 + stated % 7}"},
                             file=("bytes.uff", b"".join(lines)), status=201,
                             accept=lambda r: "read_leniently" in r.json()["flags"]))
    return cases


def _check(case: Case, r: Any) -> str | None:
    """Why the answer to ``case`` is wrong, or None."""
    if r.status_code >= 500:
        return f"{r.status_code}: {r.text[:200]}"
    if case.status is not None and r.status_code != case.status:
        return f"status {r.status_code}, expected {case.status}: {r.text[:200]}"
    if case.accept is not None:
        return None if case.accept(r) else f"accepted without the documented note: {r.text[:200]}"
    if not 400 <= r.status_code < 500:
        return f"accepted ({r.status_code}): {r.text[:200]}"
    if case.key == "web":
        return None  # the dashboard answers an HTML page with the reason
    try:
        error = r.json()["error"]
    except (ValueError, KeyError, TypeError):
        return f"{r.status_code} without the JSON error body: {r.text[:200]}"
    if not error.get("code") or not error.get("message"):
        return f"no code or message: {error}"
    if case.unnamed:
        return None
    named = error.get("field")
    if not named:
        return f"{r.status_code} {error['code']} names no field: {error['message'][:160]}"
    if case.field is not None and not str(named).startswith(case.field):
        return f"names {named!r}, expected {case.field!r}: {error['message'][:160]}"
    return None


def test_the_malformed_corpus_is_refused_naming_the_field(make_app, keys, records, engine):
    uff = records.uff58b("corpus.uff").read_bytes()
    cases = build_cases(uff)
    assert len(cases) >= 300, len(cases)
    app = make_app()
    failures: list[str] = []
    statuses: dict[int, int] = {}
    with TestClient(app, base_url="http://testserver", raise_server_exceptions=False) as c, \
            TestClient(app, base_url="http://testserver", raise_server_exceptions=False) as web:
        with open(records.uff58b("corpus-run.uff", scale=2.0), "rb") as fh:  # run 1: some ids exist
            assert c.post("/api/v1/runs", files={"file": ("run.uff", fh)}, data=META,
                          headers={"X-API-Key": keys["uploader"]}).status_code == 201
        assert sign_in(web, keys["reader"]).status_code == 303  # the dashboard's cases, signed in
        for case in cases:
            kwargs = dict(case.kwargs)
            headers = dict(kwargs.pop("headers", {}))
            if case.key not in (None, "web"):
                headers["X-API-Key"] = keys[case.key]
            r = (web if case.key == "web" else c).request(case.method, case.path, headers=headers, **kwargs)
            statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
            why = _check(case, r)
            if why is not None:
                failures.append(f"[{case.family}] {case.name}: {why}")
    assert not failures, f"{len(failures)} of {len(cases)} cases ({statuses}):\n" + "\n".join(failures)
    assert not [s for s in statuses if s >= 500], statuses
