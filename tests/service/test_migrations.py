"""Alembic migrations on SQLite and PostgreSQL: up to head, down to base, up again; models == migrations."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect

from service.db import make_engine
from service.migrate import current, downgrade, ensure_schema, head, upgrade
from service.tables import Base

SCHEMA_TABLES = set(Base.metadata.tables)
INITIAL_TABLES = {"gears", "runs", "raw_samples", "features"}  # revision 0001


def _tables(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return set(inspect(conn).get_table_names()) - {"alembic_version"}
    finally:
        engine.dispose()


def test_up_down_up(empty_db_url):
    assert current(empty_db_url) is None
    upgrade(empty_db_url)
    assert current(empty_db_url) == head() and _tables(empty_db_url) == SCHEMA_TABLES
    downgrade(empty_db_url, "0001")
    assert current(empty_db_url) == "0001" and _tables(empty_db_url) == INITIAL_TABLES
    downgrade(empty_db_url, "base")
    assert current(empty_db_url) is None and _tables(empty_db_url) == set()
    upgrade(empty_db_url, "head")
    assert current(empty_db_url) == head() and _tables(empty_db_url) == SCHEMA_TABLES


def test_models_match_migrations(db_url):
    engine = make_engine(db_url)
    try:
        with engine.connect() as conn:
            diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata)
    finally:
        engine.dispose()
    assert diff == []


def test_ensure_schema_initialises_only_empty_databases(empty_db_url):
    engine = make_engine(empty_db_url)
    try:
        assert ensure_schema(engine) == "initialised"
        assert ensure_schema(engine) == "current"
        downgrade(engine=engine, revision="base")
        assert ensure_schema(engine) == "initialised"  # base: no tables left
    finally:
        engine.dispose()


def test_ensure_schema_refuses_a_database_behind(empty_db_url, monkeypatch):
    engine = make_engine(empty_db_url)
    try:
        upgrade(engine=engine)
        monkeypatch.setattr("service.migrate.head", lambda: "9999")
        with pytest.raises(RuntimeError, match="shimmylab db upgrade"):
            ensure_schema(engine)
    finally:
        engine.dispose()


def test_sqlite_pragmas(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'sub' / 'dir' / 'p.db'}")
    try:
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 30000
    finally:
        engine.dispose()
    assert (tmp_path / "sub" / "dir" / "p.db").exists()
