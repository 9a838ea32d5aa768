"""A typed Python client of the shimmylab REST API (synchronous, over httpx).

::

    from service.client import Client

    with Client("http://127.0.0.1:8000", api_key="shm_...") as lab:   # or SHIMMYLAB_API_KEY
        runs = lab.runs(gear="bench-uav")                  # every matching run
        runs.to_frame()                                    # pandas: one row per run (per="channel": per channel)
        job = lab.calibrate("bench-uav", vary=["k_lambda", "c_theta"])
        cal = job.wait()                                   # the calibration, once the job has succeeded
        cal.to_frame("residuals")
        lab.predict_grid("bench-uav", strut_outer_length=[0.12, 0.14], speed=[8, 12]).to_frame()

Answers are the API's own pydantic response models (:mod:`service.api`), or subclasses of them that only
add ``to_frame()``: one definition of every field. The tables are those of :mod:`service.tables_export`,
the same columns as the exports ``format=csv`` (units in the names: ``speed_m_s``).

Every error answer raises :class:`ShimmylabError` with the API's ``code``, ``field`` and ``message``
(and the HTTP ``status``); a server that cannot be reached raises it too (``code`` ``connection_error``, or
``timeout`` past the client's timeout), and so does an answer that is not JSON (``invalid_response``).
"""

from __future__ import annotations

import json
import math
import numbers
import os
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from datetime import date, datetime
from itertools import product
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from service import tables_export as tx
from service.api.calibrations import CalibrationAccepted, CalibrationDetail, CalibrationPage
from service.api.gears import GearList, GearOut, GearRegisteredOut
from service.api.jobs import JobOut
from service.api.predictions import PredictionBatchOut, PredictionOut
from service.api.runs import RunOut, RunPage, UploadOut

#: Environment variable of the API key.
API_KEY_ENV = "SHIMMYLAB_API_KEY"
#: Conditions per ``POST /predictions`` request (the server's default ``max_batch_predictions``) [-].
BATCH_SIZE = 200
#: Runs per ``GET /runs`` page (the API's largest) [-].
PAGE_SIZE = 1000
#: Bytes per chunk of an upload (progress is reported per chunk).
UPLOAD_CHUNK = 256 * 1024
FINISHED = ("succeeded", "failed", "skipped")


class ShimmylabError(Exception):
    """An error answer of the API (or no answer): ``status`` (HTTP, None without an answer), ``code`` (the API's
    stable code, e.g. ``outside_envelope``), ``field`` (the request field at fault, or None), ``message``, and
    ``body`` (the whole ``error`` object: ``violations``, ``envelope``, ``retry_after``, ...)."""

    def __init__(self, status: int | None, code: str, message: str, field: str | None = None,
                 body: Mapping[str, Any] | None = None) -> None:
        super().__init__(f"{status or '-'} {code}" + (f" ({field})" if field else "") + f": {message}")
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.body = dict(body or {})


# ------------------------------------------------------------------------------------------ answers


class Runs(RunPage):
    """Runs (``GET /runs``, every page) with their table."""

    def to_frame(self, per: str = "run") -> Any:
        """One row per run (``per="run"``: condition, record, primary-channel features) or per channel
        (``per="channel"``), the columns of ``GET /runs?format=csv&per=...``."""
        docs = [r.model_dump(mode="json") for r in self.items]
        return _runs_frame(docs, per)


class Run(RunOut):
    """One run with its table."""

    def to_frame(self, per: str = "channel") -> Any:
        """The run's channels, one row each (``per="run"``: the run as one row)."""
        return _runs_frame([self.model_dump(mode="json")], per)


class Upload(UploadOut):
    """The run an upload stored (``created`` false: the same bytes and metadata were stored before)."""

    def to_frame(self, per: str = "channel") -> Any:
        """The run's channels, one row each (``per="run"``: the run as one row)."""
        return _runs_frame([self.model_dump(mode="json")], per)


def _runs_frame(docs: list[dict[str, Any]], per: str) -> Any:
    if per == "run":
        return tx.frame(tx.RUN_COLUMNS, tx.run_rows(docs))
    if per == "channel":
        return tx.frame(tx.CHANNEL_COLUMNS, tx.channel_rows(docs))
    raise ValueError(f"per = {per!r}: expected 'run' or 'channel'")


#: The tables of a calibration (those of the export ``table=``).
CALIBRATION_TABLES = tx.CALIBRATION_TABLES


class Calibration(CalibrationDetail):
    """A calibration (``GET /calibrations/{id}``) with its tables."""

    def to_frame(self, table: str = "coefficients") -> Any:
        """``coefficients`` (fitted value ± stderr, and the fixed ones, with their unit), ``covariance`` (every
        pair of fitted ones: correlation and covariance) or ``residuals`` (normalised, per run, channel and
        feature): the columns of ``GET /calibrations/{id}?format=csv&table=...``."""
        if table not in CALIBRATION_TABLES:
            raise ValueError(f"table = {table!r}: expected one of {', '.join(CALIBRATION_TABLES)}")
        cols, rows = CALIBRATION_TABLES[table]
        return tx.frame(cols, rows(self.model_dump(mode="json")))


class Prediction(PredictionOut):
    """A prediction at one condition, with its table (one row)."""

    def to_frame(self) -> Any:
        """One row: the columns of ``POST /predictions?format=csv``."""
        return tx.frame(tx.PREDICTION_COLUMNS, [self.model_dump(mode="json")])


class Predictions(PredictionBatchOut):
    """Predictions at several conditions, in order, with their table."""

    def to_frame(self) -> Any:
        """One row per prediction: the columns of ``POST /predictions?format=csv``."""
        return tx.frame(tx.PREDICTION_COLUMNS, [p.model_dump(mode="json") for p in self.items])


class StabilityMap:
    """A stability map (``GET /stability-map`` JSON, kept as the document in :attr:`data`) with its long table."""

    def __init__(self, data: dict[str, Any]) -> None:
        self.data = data

    def __getitem__(self, key: str) -> Any:
        return self.data[key]

    def to_frame(self) -> Any:
        """One row per grid node: the two axes (named with their units), the class and the least damping, the
        columns of ``GET /stability-map?format=csv``."""
        return tx.frame(tx.map_columns(self.data), tx.map_rows(self.data))


class LimitCycles:
    """Limit-cycle branches (``GET /limit-cycles`` JSON, kept as the document in :attr:`data`) with their long
    table."""

    def __init__(self, data: dict[str, Any]) -> None:
        self.data = data

    def __getitem__(self, key: str) -> Any:
        return self.data[key]

    def to_frame(self) -> Any:
        """One row per orbit: branch, mode, speed [m/s], period [s], frequency [Hz], the amplitudes of theta and
        phi [rad] and of the vibrometer velocity [m/s], stable."""
        return tx.frame(tx.cycle_columns(self.data), tx.cycle_rows(self.data))


class CalibrationJob:
    """The job of a calibration: :meth:`refresh` its state, :meth:`wait` for the calibration."""

    def __init__(self, client: Client, job: JobOut) -> None:
        self.client = client
        self.job = job

    @property
    def id(self) -> int:
        return self.job.id

    @property
    def status(self) -> str:
        return self.job.status

    @property
    def progress(self) -> dict[str, Any]:
        """``stage``, ``evaluations``, ``chisqr``, ... as the job last reported them."""
        return self.job.progress

    def refresh(self) -> JobOut:
        """The job's state now."""
        self.job = self.client.job(self.job.id)
        return self.job

    def wait(self, timeout: float = 600.0, poll: float = 0.5,
             progress: Callable[[JobOut], None] | None = None) -> Calibration:
        """Poll every ``poll`` [s] until the job has finished (``progress(job)`` after each poll) and return its
        calibration; :class:`ShimmylabError` (``code`` ``job_failed`` / ``job_skipped``, or ``timeout`` when it is
        still queued or running after ``timeout`` [s]: the job goes on, :meth:`wait` again) otherwise."""
        end = time.monotonic() + timeout
        while True:
            job = self.refresh()
            if progress is not None:
                progress(job)
            if job.status in FINISHED:
                break
            if time.monotonic() > end:
                raise ShimmylabError(None, "timeout", f"job {job.id} still {job.status} after {timeout} s",
                                     field="job_id")
            time.sleep(poll)
        if job.status != "succeeded" or job.calibration_id is None:
            raise ShimmylabError(None, f"job_{job.status}", f"job {job.id} {job.status}: "
                                 f"{job.error or job.message or 'no calibration'}", field="job_id")
        return self.client.calibration(job.calibration_id)


# ------------------------------------------------------------------------------------------- client


class Client:
    """The shimmylab REST API from Python.

    Parameters
    ----------
    url : str
        The server, e.g. ``http://127.0.0.1:8000`` (a trailing ``/api/v1`` is accepted).
    api_key : str, optional
        ``shm_...``; default the environment variable ``SHIMMYLAB_API_KEY``; none: anonymous reads.
    timeout : float
        Seconds per request (predictions and maps compute: allow for it) [s].
    rate_limit_wait : float
        Longest time one call may wait on ``429 rate_limited`` answers, retrying after each one's ``Retry-After``
        [s] (an anonymous client gets a few predictions or maps a minute: a large ``predict_grid`` waits instead
        of failing half-way). 0: raise at once. An upload is never sent twice.
    transport : httpx.BaseTransport, optional
        Another transport (tests).
    """

    def __init__(self, url: str = "http://127.0.0.1:8000", api_key: str | None = None, *, timeout: float = 120.0,
                 rate_limit_wait: float = 120.0, transport: httpx.BaseTransport | None = None) -> None:
        base = url.rstrip("/").removesuffix("/api/v1")
        key = api_key if api_key is not None else os.environ.get(API_KEY_ENV)
        headers = {"X-API-Key": key} if key else {}
        self.url = base
        self.rate_limit_wait = rate_limit_wait
        self.http = httpx.Client(base_url=f"{base}/api/v1", headers=headers, timeout=timeout, transport=transport)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connections."""
        self.http.close()

    # -------------------------------------------------------------------------------------- plumbing

    def request(self, method: str, path: str, **kw: Any) -> httpx.Response:
        """Send a request to ``/api/v1{path}``; :class:`ShimmylabError` for an error answer or none. A ``429`` is
        retried after its ``Retry-After`` while :attr:`rate_limit_wait` [s] allows (not a streamed body)."""
        replayable = not isinstance(kw.get("content"), Iterator)
        waited = 0.0
        while True:
            try:
                r = self.http.request(method, path, **kw)
            except httpx.TimeoutException as exc:
                raise ShimmylabError(None, "timeout", f"{method} {self.url}/api/v1{path}: no answer within the "
                                     f"client's timeout ({exc}); a larger Client(timeout=...) [s] waits "
                                     "longer") from exc
            except httpx.TransportError as exc:
                raise ShimmylabError(None, "connection_error", f"{method} {self.url}/api/v1{path}: {exc}") from exc
            if r.status_code < 400:
                return r
            err = _error(r)
            delay = _retry_after(r, err)
            if r.status_code != 429 or not replayable or delay is None or waited + delay > self.rate_limit_wait:
                raise err
            time.sleep(delay)
            waited += delay

    def _json(self, method: str, path: str, **kw: Any) -> Any:
        """The JSON document of a success answer; :class:`ShimmylabError` ``invalid_response`` when the body is not
        JSON (a proxy's login page, a URL that is not a shimmylab server)."""
        r = self.request(method, path, **kw)
        try:
            return r.json()
        except ValueError as exc:
            raise ShimmylabError(r.status_code, "invalid_response", f"{method} {self.url}/api/v1{path} answered "
                                 f"{r.headers.get('content-type', 'no content type')}, not JSON: "
                                 f"{r.text[:200]!r}") from exc

    # ------------------------------------------------------------------------------------------ runs

    def runs(self, *, gear: str | None = None, strut_outer_length: float | None = None,
             strut_outer_length_tol: float | None = None, strut_outer_length_min: float | None = None,
             strut_outer_length_max: float | None = None, speed_min: float | None = None,
             speed_max: float | None = None, limit: int | None = None, offset: int = 0) -> Runs:
        """The runs matching the filters [SI units, bounds inclusive], by id: every one (page after page), or at
        most ``limit`` from ``offset``."""
        filters = {k: v for k, v in {"gear": gear, "strut_outer_length": strut_outer_length,
                                     "strut_outer_length_tol": strut_outer_length_tol,
                                     "strut_outer_length_min": strut_outer_length_min,
                                     "strut_outer_length_max": strut_outer_length_max, "speed_min": speed_min,
                                     "speed_max": speed_max}.items() if v is not None}
        if limit is not None and limit < 0:
            raise ValueError(f"limit = {limit}: expected a count >= 0, or None for every matching run")
        items: list[Any] = []
        total = 0
        at = offset
        while limit is None or len(items) < limit:
            size = PAGE_SIZE if limit is None else min(PAGE_SIZE, limit - len(items))
            page = RunPage.model_validate(self._json("GET", "/runs", params={**filters, "limit": size, "offset": at}))
            items += page.items
            total = page.total
            at += len(page.items)
            if len(page.items) < size:
                break
        return Runs(total=total, limit=len(items), offset=offset, items=items)

    def run(self, run_id: int) -> Run:
        """One run: condition, record, features, channels."""
        return Run.model_validate(self._json("GET", f"/runs/{run_id}"))

    def upload(self, path: str | Path, metadata: Mapping[str, Any], *,
               channels: Sequence[Mapping[str, Any]] | None = None,
               progress: Callable[[int, int], None] | None = None) -> Upload:
        """Upload a record file (UFF 58 / 58b, CSV or TXT) with its metadata (``gear``, ``strut_outer_length``
        [m], ``speed`` [m/s], optional ``load`` [N], ...; the fields of ``POST /runs``) and, for a multi-record
        file, its channel mapping (``[{"record": 1, "role": "lateral", "position": 0.08}, ...]``).
        ``progress(bytes_sent, bytes_total)`` is called as the file goes out."""
        fields = {k: _form_value(v) for k, v in metadata.items() if v is not None}
        if channels is not None:
            fields["channels"] = json.dumps(list(channels), default=_json_scalar)
        body, length, ctype = _multipart(Path(path), fields, progress)
        return Upload.model_validate(self._json("POST", "/runs", content=body, headers={
            "Content-Type": ctype, "Content-Length": str(length)}))

    # -------------------------------------------------------------------------------- calibrations

    def calibrate(self, gear: str, *, vary: Sequence[str] | None = None, runs: Sequence[int] | None = None,
                  **options: Any) -> CalibrationJob:
        """Start a calibration of ``gear`` (fitting ``vary`` on ``runs``, default every included run; other
        options as ``POST /calibrations``: ``variant``, ``method``, ``posterior``, ...); the job handle."""
        body: dict[str, Any] = {"gear": gear, **options}
        if vary is not None:
            body["vary"] = list(vary)
        if runs is not None:
            body["runs"] = list(runs)
        accepted = CalibrationAccepted.model_validate(self._json("POST", "/calibrations", json=body))
        return CalibrationJob(self, accepted.job)

    def job(self, job_id: int) -> JobOut:
        """A job's state."""
        return JobOut.model_validate(self._json("GET", f"/jobs/{job_id}"))

    def calibration(self, calibration_id: int) -> Calibration:
        """A calibration: parameters ± stderr, correlation, fit statistics, residuals, identifiability."""
        return Calibration.model_validate(self._json("GET", f"/calibrations/{calibration_id}"))

    def calibrations(self, *, gear: str | None = None, status: str | None = None, limit: int = 50,
                     offset: int = 0) -> CalibrationPage:
        """A page of calibrations, newest first."""
        params = {k: v for k, v in {"gear": gear, "status": status, "limit": limit, "offset": offset}.items()
                  if v is not None}
        return CalibrationPage.model_validate(self._json("GET", "/calibrations", params=params))

    # --------------------------------------------------------------------------------- predictions

    def predict(self, gear: str, *, strut_outer_length: float, speed: float, load: float | None = None,
                pressure: float | None = None, speed_min: float | None = None, speed_max: float | None = None,
                calibration: str | int = "latest", uncertainty: str = "linearised", features: bool = True,
                extrapolate: bool = False) -> Prediction:
        """Stability, modes, critical speeds and predicted bench features at one condition [SI units]."""
        params = {"gear": gear, "strut_outer_length": strut_outer_length, "speed": speed, "load": load,
                  "pressure": pressure, "speed_min": speed_min, "speed_max": speed_max,
                  "calibration": str(calibration), "uncertainty": uncertainty, "features": _flag(features),
                  "extrapolate": _flag(extrapolate)}
        r = self._json("GET", "/predictions", params={k: v for k, v in params.items() if v is not None})
        return Prediction.model_validate(r)

    def predict_batch(self, gear: str, conditions: Iterable[Mapping[str, Any]], *, calibration: str | int = "latest",
                      uncertainty: str = "linearised", features: bool = True, extrapolate: bool = False) -> Predictions:
        """Predictions at each condition (dicts with ``strut_outer_length``, ``speed`` and optionally ``load``,
        ``pressure``, ``speed_min``, ``speed_max``), in order, sent :data:`BATCH_SIZE` per request."""
        conds = [{k: v for k, v in c.items() if v is not None} for c in conditions]
        items: list[Any] = []
        out: PredictionBatchOut | None = None
        for start in range(0, len(conds), BATCH_SIZE) if conds else [0]:
            body = {"gear": gear, "calibration": str(calibration), "uncertainty": uncertainty, "features": features,
                    "extrapolate": extrapolate, "conditions": conds[start:start + BATCH_SIZE]}
            out = PredictionBatchOut.model_validate(self._json("POST", "/predictions", json=body))
            items += out.items
        assert out is not None
        return Predictions(gear=out.gear, calibration_id=out.calibration_id, items=items)

    def predict_grid(self, gear: str, *, strut_outer_length: Iterable[float], speed: Iterable[float],
                     load: float | None = None, pressure: float | None = None, **options: Any) -> Predictions:
        """Predictions over the grid of every strut length and speed (strut length outer, speed inner)."""
        grid = [{"strut_outer_length": float(L), "speed": float(V), "load": load, "pressure": pressure}
                for L, V in product(list(strut_outer_length), list(speed))]
        return self.predict_batch(gear, grid, **options)

    def stability_map(self, gear: str, *, x: str = "speed:5:20", y: str | None = None, nx: int = 61, ny: int = 61,
                      calibration: str | int | None = None, extrapolate: bool = False, curves: bool = True,
                      band: bool = True, **fixed: float) -> StabilityMap:
        """The stability map of two parameters (axes ``NAME:LO:HI`` [SI units]; fixed conditions ``speed``,
        ``strut_outer_length``, ``load``, ``pressure`` as keywords)."""
        params: dict[str, Any] = {"gear": gear, "x": x, "y": y, "nx": nx, "ny": ny, "extrapolate": _flag(extrapolate),
                                  "curves": _flag(curves), "band": _flag(band), **fixed,
                                  "calibration": None if calibration is None else str(calibration)}
        return StabilityMap(self._json("GET", "/stability-map",
                                       params={k: v for k, v in params.items() if v is not None}))

    def limit_cycles(self, gear: str, *, speed_min: float = 2.0, speed_max: float = 120.0,
                     calibration: str | int | None = None, extrapolate: bool = False, **options: Any) -> LimitCycles:
        """The limit-cycle branches from every Hopf point in [speed_min, speed_max] [m/s]; further query
        parameters of ``GET /limit-cycles`` as keywords (``strut_outer_length`` [m], ``load`` [N], ``points``,
        ``z_m`` [m], ...)."""
        params: dict[str, Any] = {"gear": gear, "speed_min": speed_min, "speed_max": speed_max,
                                  "extrapolate": _flag(extrapolate),
                                  "calibration": None if calibration is None else str(calibration), **options}
        return LimitCycles(self._json("GET", "/limit-cycles", params={k: v for k, v in params.items()
                                                                      if v is not None}))

    # --------------------------------------------------------------------------------------- gears

    def gears(self, *, limit: int = 100, offset: int = 0) -> GearList:
        """A page of the registered gears, by name (``limit`` at most 1000; ``total`` says how many there are)."""
        if limit < 1 or offset < 0:
            raise ValueError(f"limit must be >= 1 and offset >= 0, not {limit} and {offset}")
        return GearList.model_validate(self._json("GET", "/gears", params={"limit": limit, "offset": offset}))

    def gear(self, name: str) -> GearOut:
        """A gear's latest version, its envelope, derived quantities and versions."""
        return GearOut.model_validate(self._json("GET", f"/gears/{name}"))

    def register_gear(self, path: str | Path, *, name: str | None = None) -> GearRegisteredOut:
        """Register a gear file (TOML): a new version (``created``), or the existing one with the same content."""
        params = {"name": name} if name else None
        return GearRegisteredOut.model_validate(self._json("POST", "/gears", content=Path(path).read_bytes(),
                                                           params=params, headers={"Content-Type": "application/toml"}))

    # ------------------------------------------------------------------------------------- exports

    def export(self, what: str, fmt: str = "csv", **params: Any) -> bytes:
        """The bytes of an export: ``what`` ``runs`` (params: the filters, ``per``), ``calibration`` (``id``,
        ``table``), ``stability-map`` (the map's query) or ``predictions`` (the body of ``POST /predictions``:
        ``gear``, ``conditions``, ``calibration``, ...; at most :data:`BATCH_SIZE` conditions); ``fmt`` ``csv`` or
        ``parquet``."""
        if what == "predictions":
            body = {k: v for k, v in params.items() if v is not None}
            return self.request("POST", "/predictions", params={"format": fmt}, json=body).content
        if what == "runs":
            path = "/runs"
        elif what == "calibration":
            path = f"/calibrations/{params.pop('id')}"
        elif what == "stability-map":
            path = "/stability-map"
        else:
            raise ValueError(f"what = {what!r}: expected 'runs', 'calibration', 'stability-map' or 'predictions'")
        query = {k: (_flag(v) if isinstance(v, bool) else v) for k, v in params.items() if v is not None}
        return self.request("GET", path, params={**query, "format": fmt}).content


def _flag(value: bool) -> str:
    return "true" if value else "false"


def _form_value(value: Any) -> str:
    """The text of a form field: a number as the shortest text of its double (numpy scalars too: the ``repr`` of
    ``numpy.float64(0.17)`` is ``np.float64(0.17)``, which the API cannot read), a flag as ``true``/``false``, a
    time as ISO 8601, a list or mapping (``channels`` given in the metadata) as JSON."""
    if isinstance(value, list | tuple | Mapping):
        return json.dumps(value if isinstance(value, Mapping) else list(value), default=_json_scalar)
    if isinstance(value, bool | np.bool_):
        return _flag(bool(value))
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        return repr(float(value))
    if isinstance(value, datetime | date):
        return value.isoformat()
    return str(value)


def _retry_after(r: httpx.Response, err: ShimmylabError) -> float | None:
    """The seconds a 429 answer asks to wait (its ``Retry-After`` header, else the error's ``retry_after``)."""
    for value in (r.headers.get("Retry-After"), err.body.get("retry_after")):
        try:
            delay = float(value)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            continue
        if math.isfinite(delay) and delay >= 0:
            return delay
    return None


def _json_scalar(value: Any) -> Any:
    """A numpy scalar as the Python number ``json`` writes (a channel's ``point`` from a DataFrame)."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def _error(r: httpx.Response) -> ShimmylabError:
    """The :class:`ShimmylabError` of an error answer (the API's ``{"error": {...}}`` body, or its status)."""
    try:
        err = r.json()["error"]
        return ShimmylabError(r.status_code, str(err["code"]), str(err.get("message", "")), err.get("field"), err)
    except (ValueError, KeyError, TypeError):
        return ShimmylabError(r.status_code, f"http_{r.status_code}", r.text[:500])


def _multipart(path: Path, fields: Mapping[str, str], progress: Callable[[int, int], None] | None
               ) -> tuple[Iterator[bytes], int, str]:
    """A multipart/form-data body of ``fields`` and the file ``path`` as ``file``, streamed from the disk in
    :data:`UPLOAD_CHUNK` pieces (``progress(sent, total)`` after each); its length and Content-Type."""
    boundary = f"shimmylab-{uuid.uuid4().hex}"
    head = b"".join(f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode()
                    for k, v in fields.items())
    name = path.name.replace('"', "%22")
    head += (f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="{name}"\r\n'
             "Content-Type: application/octet-stream\r\n\r\n").encode()
    tail = f"\r\n--{boundary}--\r\n".encode()
    size = path.stat().st_size

    def body() -> Iterator[bytes]:
        yield head
        sent = 0
        with path.open("rb") as fh:
            while chunk := fh.read(UPLOAD_CHUNK):
                sent += len(chunk)
                yield chunk
                if progress is not None:
                    progress(sent, size)
        if progress is not None and size == 0:
            progress(0, 0)
        yield tail

    return body(), len(head) + size + len(tail), f"multipart/form-data; boundary={boundary}"
