"""Service configuration from environment variables (prefix ``SHIMMYLAB_``), with laptop defaults.

Every setting is an attribute of :class:`Settings`; its environment variable is the upper-case name with
the prefix, e.g. ``SHIMMYLAB_DATABASE_URL``. :func:`get_settings` reads the environment once per
process; tests build ``Settings(...)`` directly or call ``get_settings.cache_clear()``.
"""

from __future__ import annotations

from functools import lru_cache

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

#: Default database: an embedded SQLite file under ``./var/`` (created on first use).
DEFAULT_DATABASE_URL = "sqlite:///./var/shimmylab.db"
MiB = 1024 * 1024


class Settings(BaseSettings):
    """Configuration of the shimmylab service (database, ingestion limits).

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
    progress_min_bytes : int
        Files at least this large show a progress bar on the command line [bytes]. Default 8 MiB.
    """

    model_config = SettingsConfigDict(env_prefix="SHIMMYLAB_", extra="ignore")

    database_url: str = Field(DEFAULT_DATABASE_URL, description="SQLAlchemy database URL")
    database_echo: bool = Field(False, description="log SQL statements")
    sqlite_busy_timeout_ms: int = Field(30_000, ge=0, description="SQLite busy timeout [ms]")
    max_upload_bytes: int = Field(512 * MiB, gt=0, description="largest accepted record file [bytes]")
    progress_min_bytes: int = Field(8 * MiB, ge=0, description="files this large show progress [bytes]")

    @field_validator("database_url")
    @classmethod
    def _normalise_url(cls, value: str) -> str:
        return normalise_database_url(value)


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
