"""Helpers of the tests that store runs in a database of their own: a new SQLite database with the bundled gears,
and runs of one record at several conditions (imported by the test modules)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from sqlalchemy import Engine

from service.db import make_engine
from service.gears import register_bundled
from service.ingest import ingest
from service.migrate import upgrade


def bundled_sqlite(directory: Path, name: str = "web.db") -> tuple[str, Engine]:
    """A new SQLite database ``directory / name``, migrated to the newest revision, with the bundled gears
    registered: (URL, engine); the caller disposes of the engine."""
    url = f"sqlite:///{directory / name}"
    upgrade(url)
    engine = make_engine(url)
    register_bundled(engine)
    return url, engine


def ingest_conditions(engine: Engine, record: Path, conditions: Sequence[tuple[str, float, float]]) -> dict[str, int]:
    """Store ``record`` as a bench-uav run once per (label, L1 [m], V [m/s]) of ``conditions``, in order:
    label -> run id."""
    return {label: ingest(engine, record, {"gear": "bench-uav", "label": label, "strut_outer_length": length,
                                           "speed": speed}).run_id
            for label, length, speed in conditions}
