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

Here: :class:`Client` and :class:`CalibrationJob`; the answer types are :mod:`service.client_answers`, the error
and what goes over the wire (form fields, the upload body, ``Retry-After``) :mod:`service.client_http`. Every
public name is importable from here.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from itertools import product
from pathlib import Path
from typing import Any

import httpx

from service.api.calibrations import CalibrationAccepted, CalibrationPage
from service.api.gears import GearList, GearOut, GearRegisteredOut
from service.api.jobs import JobOut
from service.api.predictions import PredictionBatchOut
from service.api.runs import RunPage
from service.client_answers import (
    CALIBRATION_TABLES,
    Calibration,
    LimitCycles,
    Prediction,
    Predictions,
    Run,
    Runs,
    StabilityMap,
    Upload,
)
from service.client_http import (
    UPLOAD_CHUNK,
    ShimmylabError,
    error_of,
    flag,
    form_value,
    json_scalar,
    multipart_body,
    retry_after,
)

__all__ = [
    "API_KEY_ENV", "BATCH_SIZE", "CALIBRATION_TABLES", "FINISHED", "PAGE_SIZE", "UPLOAD_CHUNK", "Calibration",
    "CalibrationJob", "Client", "LimitCycles", "Prediction", "Predictions", "Run", "Runs", "ShimmylabError",
    "StabilityMap", "Upload",
]

#: Environment variable of the API key.
API_KEY_ENV = "SHIMMYLAB_API_KEY"
#: Conditions per ``POST /predictions`` request (the server's default ``max_batch_predictions``) [-].
BATCH_SIZE = 200
#: Runs per ``GET /runs`` page (the API's largest) [-].
PAGE_SIZE = 1000
FINISHED = ("succeeded", "failed", "skipped")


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
            err = error_of(r)
            delay = retry_after(r, err)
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
        fields = {k: form_value(v) for k, v in metadata.items() if v is not None}
        if channels is not None:
            fields["channels"] = json.dumps(list(channels), default=json_scalar)
        body, length, ctype = multipart_body(Path(path), fields, progress)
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
                  "calibration": str(calibration), "uncertainty": uncertainty, "features": flag(features),
                  "extrapolate": flag(extrapolate)}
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
        params: dict[str, Any] = {"gear": gear, "x": x, "y": y, "nx": nx, "ny": ny, "extrapolate": flag(extrapolate),
                                  "curves": flag(curves), "band": flag(band), **fixed,
                                  "calibration": None if calibration is None else str(calibration)}
        return StabilityMap(self._json("GET", "/stability-map",
                                       params={k: v for k, v in params.items() if v is not None}))

    def limit_cycles(self, gear: str, *, speed_min: float = 2.0, speed_max: float = 120.0,
                     calibration: str | int | None = None, extrapolate: bool = False, **options: Any) -> LimitCycles:
        """The limit-cycle branches from every Hopf point in [speed_min, speed_max] [m/s]; further query
        parameters of ``GET /limit-cycles`` as keywords (``strut_outer_length`` [m], ``load`` [N], ``points``,
        ``z_m`` [m], ...)."""
        params: dict[str, Any] = {"gear": gear, "speed_min": speed_min, "speed_max": speed_max,
                                  "extrapolate": flag(extrapolate),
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
        query = {k: (flag(v) if isinstance(v, bool) else v) for k, v in params.items() if v is not None}
        return self.request("GET", path, params={**query, "format": fmt}).content
