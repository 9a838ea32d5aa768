"""Alembic migrations, configured in code (no ``alembic.ini`` needed).

    >>> from service.migrate import upgrade, current, head
    >>> upgrade("sqlite:///./var/shimmylab.db")      # doctest: +SKIP
    >>> current("sqlite:///./var/shimmylab.db") == head()   # doctest: +SKIP

The scripts live in the project's ``migrations/`` directory (``env.py``, ``versions/``), installed as the
resource package ``shimmylab_migrations``. The same
functions serve the CLI (``shimmylab db upgrade``), the service at start-up and the tests, on SQLite and
PostgreSQL alike; ``migrations/env.py`` uses batch mode (``render_as_batch``) so that SQLite can alter
tables too.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from importlib import resources
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, inspect

from service.db import make_engine
from service.settings import get_settings

#: ``migrations/`` beside this code in a source checkout (it wins, so that a checkout -- or a git worktree sharing
#: another checkout's editable install -- runs its own scripts).
_CHECKOUT_MIGRATIONS = Path(__file__).resolve().parents[1] / "migrations"
#: The Alembic script directory: ``migrations/`` of the project, installed as the resource package
#: ``shimmylab_migrations`` (a directory on disk, as Alembic needs).
MIGRATIONS_DIR = (_CHECKOUT_MIGRATIONS if (_CHECKOUT_MIGRATIONS / "env.py").is_file()
                  else Path(str(resources.files("shimmylab_migrations"))).resolve())


def alembic_config(url: str | None = None, *, engine: Engine | None = None) -> Config:
    """An Alembic :class:`~alembic.config.Config` for ``url`` (default: the settings' database URL).

    When ``engine`` is given, ``migrations/env.py`` runs on a connection of that engine (so the SQLite
    pragmas and an existing pool are reused).
    """
    if not (MIGRATIONS_DIR / "env.py").is_file():
        raise FileNotFoundError(f"Alembic scripts not found in {MIGRATIONS_DIR}")
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    # '%' must be doubled for configparser interpolation.
    db_url = url if url is not None else (engine.url.render_as_string(hide_password=False) if engine
                                          else get_settings().database_url)
    cfg.set_main_option("sqlalchemy.url", str(db_url).replace("%", "%%"))
    cfg.attributes["engine"] = engine
    return cfg


@contextmanager
def _engine_of(url: str | None, engine: Engine | None) -> Iterator[Engine]:
    """``engine``, or a new engine of ``url`` that is disposed of afterwards."""
    if engine is not None:
        yield engine
        return
    eng = make_engine(url)
    try:
        yield eng
    finally:
        eng.dispose()


def upgrade(url: str | None = None, revision: str = "head", *, engine: Engine | None = None) -> None:
    """Apply migrations up to ``revision`` (default the newest)."""
    with _engine_of(url, engine) as eng:
        command.upgrade(alembic_config(engine=eng), revision)


def downgrade(url: str | None = None, revision: str = "-1", *, engine: Engine | None = None) -> None:
    """Revert migrations down to ``revision`` (``base`` removes every table of the schema)."""
    with _engine_of(url, engine) as eng:
        command.downgrade(alembic_config(engine=eng), revision)


def current(url: str | None = None, *, engine: Engine | None = None) -> str | None:
    """The database's current revision, or None for a database without migrations applied."""
    with _engine_of(url, engine) as eng, eng.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def head() -> str:
    """The newest revision of the migration scripts."""
    heads = ScriptDirectory.from_config(alembic_config("sqlite://")).get_heads()
    if len(heads) != 1:
        raise RuntimeError(f"migrations have {len(heads)} heads ({', '.join(heads)}); expected one")
    return heads[0]


def is_empty(engine: Engine) -> bool:
    """True when the database holds no tables (a fresh database, or one downgraded to base)."""
    with engine.connect() as conn:
        return not (set(inspect(conn).get_table_names()) - {"alembic_version"})


def ensure_schema(engine: Engine, *, initialise_empty: bool = True) -> str:
    """Check that the database is at the newest revision; apply the migrations to a fresh, empty one.

    Returns the action taken: ``"current"`` or ``"initialised"``.

    Raises
    ------
    RuntimeError
        When the database is behind (or unknown to the migrations): it asks for ``shimmylab db upgrade``,
        which is never run implicitly on a database that already holds data.
    """
    rev = current(engine=engine)
    target = head()
    if rev == target:
        return "current"
    if rev is None and initialise_empty and is_empty(engine):
        upgrade(engine=engine)
        return "initialised"
    raise RuntimeError(f"database {engine.url.render_as_string(hide_password=True)} is at revision "
                       f"{rev or 'none'}, the code needs {target}: run `shimmylab db upgrade`")
