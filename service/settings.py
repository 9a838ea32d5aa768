"""Service configuration from environment variables (prefix ``SHIMMYLAB_``), with laptop defaults.

Every setting is an attribute of :class:`Settings`; its environment variable is the upper-case name with
the prefix, e.g. ``SHIMMYLAB_DATABASE_URL``. :func:`get_settings` reads the environment once per
process; tests build ``Settings(...)`` directly or call ``get_settings.cache_clear()``.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

#: Default database: an embedded SQLite file under ``./var/`` (created on first use).
DEFAULT_DATABASE_URL = "sqlite:///./var/shimmylab.db"
MiB = 1024 * 1024


class Settings(BaseSettings):
    """Configuration of the shimmylab service (database, ingestion limits, REST API access and limits).

    Attributes
    ----------
    database_url : str
        SQLAlchemy URL of the database. Default ``sqlite:///./var/shimmylab.db`` (relative to the
        working directory; the directory is created as needed). PostgreSQL:
        ``postgresql+psycopg://user@host:5432/dbname`` (psycopg 3); ``postgresql://`` and
        ``postgres://`` are accepted and mapped to the psycopg 3 driver.
    database_echo : bool
        Log every SQL statement (debugging). Default off.
    sqlite_busy_timeout_ms : int
        How long a SQLite connection waits for a concurrent writer's lock before failing [ms].
        Default 30 000: concurrent uploads queue instead of failing with "database is locked".
    max_upload_bytes : int
        Largest record file accepted for ingestion [bytes]. Default 512 MiB; a 180 s x 25 kHz record
        is ~36 MB as double-precision 58b and ~90 MB as ASCII 58. Larger files are refused
        (``IngestError`` kind ``too_large``, HTTP 413 at the API).
    max_gear_bytes : int
        Largest gear file (TOML text) the gear registry accepts [bytes]. Default 256 KiB (a commented gear file
        is ~5 kB); larger ones are refused with 422 and the limit.
    progress_min_bytes : int
        Files at least this large show a progress bar on the command line [bytes]. Default 8 MiB.
    read_requires_key : bool
        When true, every read route of the REST API needs an API key (role reader or above); default
        false: reads are open and only writes need a key.
    rate_limit_per_minute : int
        Requests per minute one client may make to the REST API (token bucket per API key, else per client
        address; the burst is the same number) [1/min]. 0, the default, switches the limit off (a lab
        network behind a proxy that limits already; the prediction benchmark runs unthrottled).
    expensive_rate_limit_per_minute : int
        Expensive reads -- ``/predictions`` (GET and POST), ``/stability-map``, a run's spectrum as PNG, a
        calibration's ``plot.png`` -- per minute per client (token bucket per API key, else per address) [1/min].
        Default 12, on top of the general limit; 0 switches it off. Without it, one anonymous request could hold a
        core for half a minute.
    expensive_rate_limit_burst : int
        Expensive reads a client may make at once before the rate applies [requests]. Default 3.
    rate_limit_exempt_role : str
        API keys of this role or above are not subject to ``expensive_rate_limit_per_minute`` (a key lifts the
        limit; a signed-in dashboard session counts as its key): ``reader`` (default: any valid key, so only
        anonymous clients are limited), ``uploader`` or ``admin``; ``none`` exempts no key.
    upload_rate_limit_per_minute : int
        Uploads (``POST /api/v1/runs``) per minute per client, on top of the general limit [1/min].
        Default 120; 0 switches it off.
    forwarded_allow_ips : str
        The reverse proxies whose ``X-Forwarded-For`` / ``X-Forwarded-Proto`` headers are believed: comma-separated
        addresses or networks (``10.0.0.5``, ``10.0.0.0/8``), or ``*`` for any peer. Default empty: none, so the
        client address (which the rate limits key on without an API key) is the connection's own peer and a
        forged ``X-Forwarded-For`` changes nothing. ``shimmylab serve`` passes it to uvicorn; set it to the
        proxy's address when the API runs behind one, or every client shares the proxy's bucket.
    cors_origins : str
        Comma-separated origins allowed by CORS (e.g. ``http://localhost:5173``), or ``*`` for any.
        Default empty: no CORS headers (same-origin use, curl, scripts).
    worker_seen_within_s : float
        ``/health`` counts the job worker healthy when a heartbeat (``workers.seen_at``) is at most this
        old [s]. Default 120. On SQLite jobs run in-process and this check does not apply.
    api_key_cache_s : float
        How long the API remembers a checked API key before looking it up again [s]. Default 5: a key
        revoked from the command line stops working within this time (at once when revoked through the
        same process). 0 looks the key up on every request.
    upload_chunk_bytes : int
        Size of the chunks an upload is copied to its named temporary file in [bytes]. Default 1 MiB.
    upload_tmp_dir : str | None
        Directory of the temporary upload files; default the system's temporary directory.
    job_retries : int
        How often a calibration job that failed on a transient error (database outage, a killed process is
        not one: see ``worker_stalled_s``) is retried, with exponential backoff [-]. Default 2. A calibration
        that fails for a reason in the data (too few runs, a fit error) is recorded ``failed`` at once.
    job_retry_wait_s : int
        Base of the exponential backoff between retries: the n-th retry waits ``job_retry_wait_s ** n`` [s].
        Default 5 (5 s, 25 s).
    job_progress_interval_s : float
        A running job writes its progress (forward-model evaluations, chi-square) to ``jobs.progress`` at
        most this often [s]. Default 1.
    schedule_tick_s : int
        How often the recalibration schedules are checked, and stalled jobs looked for [s]; must divide 60.
        Default 15. A cron expression is therefore honoured to within this time.
    worker_heartbeat_s : float
        Interval of the job workers' heartbeats (procrastinate's and ``workers.seen_at``) [s]. Default 10.
    worker_stalled_s : float
        A job whose worker sent no heartbeat for this long is taken as stalled (its worker was killed) and
        retried [s]. Default 30; keep it several times ``worker_heartbeat_s``.
    worker_concurrency : int
        Jobs one ``shimmylab worker`` runs at the same time [-]. Default 2 (a calibration and the periodic
        schedule check can run side by side).
    max_map_points : int
        Largest stability-map grid ``nx * ny`` the API computes [-]; larger requests get 422. Default 40 401
        (201 x 201).
    map_band_samples : int
        Parameter samples behind the uncertainty band of a stability map's critical boundary [-]. Default 24.
    max_batch_predictions : int
        Most conditions in one ``POST /predictions`` [-]; more get 422. Default 200.
    prediction_cache_size : int
        Predictions remembered per process, by calibration and rounded condition [-]. Default 8192.
    calibration_cache_size : int
        Loaded calibrations (fit result and gear) remembered per process [-]. Default 64 (immutable rows).
    latest_calibration_ttl_s : float
        How long ``calibration=latest`` is resolved from memory before the database is asked again [s].
        Default 5: a new calibration is used by predictions within this time.
    compute_time_budget_s : float
        Wall-time budget of one heavy request (a prediction, a batch of predictions, a stability map) [s].
        Default 30. The computation runs in a forked child process that is killed when the budget ends (or the
        client goes away); the answer is then 503 ``over_budget`` with ``Retry-After``. 0 switches the budget
        off (computed in the request's thread, no limit).
    max_speed_samples : int
        Most grid nodes along a stability map's ``speed`` axis [-]; more get 422 naming the limit. Default 2001.
    gear_rate_limit_per_minute : int
        Gear writes (``POST /api/v1/gears``, ``DELETE /api/v1/gears/{name}/versions/{version}``) per minute per API
        key, on top of the general limit [1/min]; the burst is the same number. Default 30 (a lab registers a
        handful of gears; each one registered stays in every gear list); 0 switches it off.
    mains_frequency : float
        Mains frequency of the lab [Hz], for runs whose metadata and gear file's ``[bench]`` section do not state
        one (the mains lines removed before the features are read). Default 50; 60 in the Americas.
    max_active_jobs_per_key : int
        Calibration jobs one API key may have queued or running at once [-]; a request for one more answers 429
        ``queue_full``. Default 3; 0 switches the bound off. Scheduled and bootstrap jobs belong to no key.
    calibration_time_limit_s : float
        Wall-time limit of one attempt of a calibration job [s]: a fit still running after it is stopped at its
        next forward-model evaluation and the job fails, saying so (nothing is written). Default 3600; 0 switches
        the limit off.
    max_posterior_steps : int
        Most emcee steps per walker (``posterior_steps``) a calibration requested over REST may sample [-];
        more get 422 naming the limit. Default 5000.
    """

    model_config = SettingsConfigDict(env_prefix="SHIMMYLAB_", extra="ignore")

    database_url: str = Field(DEFAULT_DATABASE_URL, description="SQLAlchemy database URL")
    database_echo: bool = Field(False, description="log SQL statements")
    sqlite_busy_timeout_ms: int = Field(30_000, ge=0, description="SQLite busy timeout [ms]")
    max_upload_bytes: int = Field(512 * MiB, gt=0, description="largest accepted record file [bytes]")
    max_gear_bytes: int = Field(256 * 1024, gt=0, description="largest accepted gear file (TOML) [bytes]")
    progress_min_bytes: int = Field(8 * MiB, ge=0, description="files this large show progress [bytes]")
    read_requires_key: bool = Field(False, description="reads of the REST API need an API key too")
    rate_limit_per_minute: int = Field(0, ge=0, description="API requests per minute per client; 0 = no limit")
    # -- expensive reads: rate limit by default, lifted by a key of rate_limit_exempt_role or above
    expensive_rate_limit_per_minute: int = Field(12, ge=0, description="expensive reads per minute per client; "
                                                 "0 = no limit")
    expensive_rate_limit_burst: int = Field(3, ge=1, description="expensive reads a client may make at once")
    rate_limit_exempt_role: Literal["reader", "uploader", "admin", "none"] = Field(
        "reader", description="keys of this role or above are not limited on expensive reads")
    upload_rate_limit_per_minute: int = Field(120, ge=0, description="uploads per minute per client; 0 = no limit")
    gear_rate_limit_per_minute: int = Field(30, ge=0, description="gear writes per minute per key; 0 = no limit")
    mains_frequency: float = Field(50.0, ge=10, lt=1000, description="default mains frequency [Hz] of a run whose "
                                   "metadata and gear state none")
    forwarded_allow_ips: str = Field("", max_length=4000, description="proxies whose X-Forwarded-For is "
                                     "trusted (addresses, networks or *); empty = none")
    cors_origins: str = Field("", description="comma-separated CORS origins, or *; empty = no CORS")
    worker_seen_within_s: float = Field(120.0, gt=0, description="a worker heartbeat this recent is healthy [s]")
    api_key_cache_s: float = Field(5.0, ge=0, description="how long a checked API key is remembered [s]")
    upload_chunk_bytes: int = Field(1 * MiB, gt=0, description="upload write chunk [bytes]")
    upload_tmp_dir: str | None = Field(None, description="directory of temporary upload files")
    job_retries: int = Field(2, ge=0, description="retries of a job after a transient error")
    job_retry_wait_s: int = Field(5, ge=1, description="exponential backoff base between retries [s]")
    job_progress_interval_s: float = Field(1.0, ge=0, description="how often a job writes its progress [s]")
    schedule_tick_s: int = Field(15, ge=1, le=60, description="schedule and stalled-job check interval [s]")
    worker_heartbeat_s: float = Field(10.0, gt=0, description="worker heartbeat interval [s]")
    worker_stalled_s: float = Field(30.0, gt=0, description="no heartbeat this long: the worker's jobs stalled [s]")
    worker_concurrency: int = Field(2, ge=1, description="jobs a worker runs at once")
    max_map_points: int = Field(40_401, ge=4, description="largest stability-map grid nx*ny")
    map_band_samples: int = Field(24, ge=0, description="parameter samples of a map's uncertainty band")
    max_batch_predictions: int = Field(200, ge=1, description="most conditions in one batch prediction")
    prediction_cache_size: int = Field(8192, ge=0, description="predictions remembered per process")
    calibration_cache_size: int = Field(64, ge=1, description="loaded calibrations remembered per process")
    latest_calibration_ttl_s: float = Field(5.0, ge=0, description="'latest' calibration remembered this long [s]")
    # ---- bounded cost of heavy requests; also max_map_points, map_band_samples, max_batch_predictions
    compute_time_budget_s: float = Field(30.0, ge=0, description="wall-time budget of a prediction or map [s]; 0: none")
    max_speed_samples: int = Field(2001, ge=2, description="most grid nodes along a map's speed axis")
    max_active_jobs_per_key: int = Field(3, ge=0, description="queued or running jobs per API key; 0 = no bound")
    calibration_time_limit_s: float = Field(3600.0, ge=0, description="wall-time limit of a calibration job [s]; "
                                            "0 = none")
    max_posterior_steps: int = Field(5000, ge=20, description="most emcee steps per walker of a REST calibration")

    @field_validator("database_url")
    @classmethod
    def _normalise_url(cls, value: str) -> str:
        return normalise_database_url(value)

    @field_validator("forwarded_allow_ips")
    @classmethod
    def _proxy_addresses(cls, value: str) -> str:
        import ipaddress

        items = [v.strip() for v in value.split(",") if v.strip()]
        for item in items:
            if item == "*" or item.startswith("unix:"):
                continue
            try:
                ipaddress.ip_network(item, strict=False)
            except ValueError:
                raise ValueError(f"forwarded_allow_ips: {item!r} is not an address or network (e.g. 10.0.0.5, "
                                 "10.0.0.0/8) or *") from None
        return ",".join(items)

    @field_validator("schedule_tick_s")
    @classmethod
    def _tick_divides_minute(cls, value: int) -> int:
        if 60 % value:
            raise ValueError(f"schedule_tick_s = {value}: expected a divisor of 60 (1, 2, 3, 4, 5, 6, 10, 12, 15, 20, "
                             "30 or 60)")
        return value


def normalise_database_url(url: str) -> str:
    """Map bare PostgreSQL URLs to the psycopg 3 driver (``postgresql+psycopg://``); others unchanged."""
    url = url.strip()
    for prefix in ("postgres://", "postgresql://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix):]
    return url


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings, read from the environment on first call."""
    return Settings()
