"""The registry's writes and look-ups: registering a gear file as a new version (:func:`register`, the bundled
files with :func:`register_bundled`), the stored versions of a name, the three look-ups (:func:`find_version`,
:func:`find_or_register_bundled`, :func:`load_or_register_bundled`), what uses a version (:func:`usage`) and
deleting an unused one (:func:`delete`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy import Engine, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from calibration.gear import GEAR_DIR, Gear, bundled_gears
from service import tables
from service.gears.errors import GearBusyError, GearConflictError, GearInUseError, GearNotFoundError
from service.gears.validation import MAX_GEAR_BYTES, load, parse


def _by_sha(session: Session, sha256: str) -> tables.Gear | None:
    return session.scalars(select(tables.Gear).where(tables.Gear.sha256 == sha256)).one_or_none()


#: Key of the PostgreSQL transaction-level advisory lock that serialises the registry's writers.
REGISTRY_LOCK = 0x5348_4D59_4745_4152  # "SHMYGEAR"
#: Attempts of :func:`register` when a concurrent writer takes the version or the content first [-].
REGISTER_ATTEMPTS = 5


def lock_registry(session: Session) -> None:
    """Serialise the gear registry's writers until the end of the session's transaction.

    PostgreSQL: a transaction-level advisory lock (:data:`REGISTRY_LOCK`), so that concurrent registrations of
    one name take their versions one after the other instead of colliding on the unique constraints. SQLite:
    a no-op -- the write sessions of the registry begin with ``BEGIN IMMEDIATE``
    (``session_scope(engine, write=True)``), which holds the database's write lock from the start.
    """
    if session.get_bind().dialect.name == "postgresql":
        session.execute(select(func.pg_advisory_xact_lock(REGISTRY_LOCK)))


def register(session: Session, toml_text: str | bytes, *, source: str, name: str | None = None,
             default_name: str | None = None, max_bytes: int = MAX_GEAR_BYTES,
             label: str | None = None) -> tuple[tables.Gear, bool]:
    """Validate and store a gear file; the caller commits.

    Parameters
    ----------
    session : Session
        An open session (the row is flushed, not committed).
    toml_text : str or bytes
        The file's text.
    source : str
        Who registers it (stored, e.g. ``cli``, ``api:key 3``, ``bundled``).
    name, default_name : str, optional
        The name given explicitly, and the name when the file has none (see :func:`parse`).
    max_bytes : int
        Size limit [bytes].
    label : str, optional
        How the file is called in error messages (its path); default the name or ``<upload>``.

    Returns
    -------
    (row, created)
        ``created`` False when the same content was registered before (its existing version).

    Raises
    ------
    InvalidGearError
        Invalid content (nothing stored).
    GearConflictError
        The same content is registered under another name.
    GearBusyError
        Concurrent writers took the next version :data:`REGISTER_ATTEMPTS` times in a row (retry shortly).

    Notes
    -----
    On SQLite open the session with ``session_scope(engine, write=True)`` (the write lock up front, so that the
    busy timeout applies); on PostgreSQL :func:`lock_registry` serialises the writers.
    """
    gear = parse(toml_text, name=name, default_name=default_name, source=label or name or default_name or "<upload>",
                 max_bytes=max_bytes)
    row = _by_sha(session, gear.sha256)
    if row is None:  # a new content: writers of the registry take their turn (an existing one locks nothing)
        lock_registry(session)
    for _attempt in range(REGISTER_ATTEMPTS):
        row = _by_sha(session, gear.sha256)
        if row is not None:
            if row.name != gear.name:
                raise GearConflictError(f"this content is registered as gear {row.name!r} version {row.version}, "
                                        f"not as {gear.name!r}; give the file its own [gear] name", key="name")
            return row, False
        top = session.scalar(select(func.max(tables.Gear.version)).where(tables.Gear.name == gear.name)) or 0
        try:
            with session.begin_nested():
                row = tables.Gear(name=gear.name, version=int(top) + 1, content=gear.text, sha256=gear.sha256,
                                  source=source[:200])
                session.add(row)
        except IntegrityError:  # a concurrent registration took this version or this content: look again
            continue
        return row, True
    raise GearBusyError(f"gear {gear.name!r}: concurrent registrations took the next version {REGISTER_ATTEMPTS} "
                        f"times; the content is valid, retry in {GearBusyError.RETRY_AFTER_S} s")


def register_bundled(engine: Engine) -> list[tuple[str, int, bool]]:
    """Register every bundled gear file (``data/gears/*.toml``), source ``bundled``; committed.

    Returns ``[(name, version, created)]``; a second call registers nothing new.
    """
    from service.db import session_scope

    out = []
    with session_scope(engine, write=True) as session:
        for stem in bundled_gears():
            row, created = register(session, (GEAR_DIR / f"{stem}.toml").read_text(encoding="utf-8"),
                                    source="bundled", name=stem, max_bytes=math.inf)  # type: ignore[arg-type]
            out.append((row.name, row.version, created))
    return out


def versions(session: Session, name: str) -> list[tables.Gear]:
    """Every stored version of ``name``, oldest first (empty when there is none)."""
    return list(session.scalars(select(tables.Gear).where(tables.Gear.name == name).order_by(tables.Gear.version)))


def _names(session: Session) -> list[str]:
    return list(session.scalars(select(tables.Gear.name).distinct().order_by(tables.Gear.name)))


def find_version(session: Session, name: str, version: int | None = None) -> tables.Gear:
    """The registered row of gear ``name``: its latest version, or exactly ``version``. Reads only: a bundled
    gear file that is not registered yet is not found (:func:`find_or_register_bundled` registers it).

    Raises
    ------
    GearNotFoundError
        Unknown name (the message lists the registered ones) or version (it lists the stored versions).
    """
    g = tables.Gear
    if version is None:
        row = session.scalars(select(g).where(g.name == name).order_by(g.version.desc()).limit(1)).first()
    else:
        row = session.scalars(select(g).where(g.name == name, g.version == version)).one_or_none()
    if row is not None:
        return row
    stored = [r.version for r in versions(session, name)]
    if stored:
        raise GearNotFoundError(f"gear {name!r} has no version {version}; stored versions: "
                                f"{', '.join(map(str, stored))}", key="version")
    names = _names(session)
    raise GearNotFoundError(f"unknown gear {name[:200]!r}; registered gears: {', '.join(names) or 'none'} "
                            "(register one with POST /api/v1/gears or `shimmylab gears add FILE`)", key="name")


def find_or_register_bundled(session: Session, name: str, version: int | None = None) -> tables.Gear:
    """:func:`find_version`, registering a bundled gear file (``data/gears/NAME.toml``, source ``bundled``) on
    first use when the registry does not hold that name yet (a database that was not bootstrapped); the caller
    commits. Needs a session that may write.

    Raises
    ------
    GearNotFoundError
        Neither registered nor bundled (or no such version).
    """
    try:
        return find_version(session, name, version)
    except GearNotFoundError:
        if version is not None or name not in bundled_gears():
            raise
    row, _ = register(session, (GEAR_DIR / f"{name}.toml").read_text(encoding="utf-8"), source="bundled",
                      name=name, max_bytes=math.inf)  # type: ignore[arg-type]
    return row


def load_or_register_bundled(engine: Engine, name: str,
                              version: int | None = None) -> tuple[tables.Gear, Gear]:
    """The row (detached, loaded) and the parsed :class:`~calibration.gear.Gear` of gear ``name`` (latest version,
    or exactly ``version``) through the registry, in sessions of its own: a read session, and a write session
    only when a bundled gear not yet registered must be registered first (:func:`find_or_register_bundled`).

    Raises
    ------
    GearNotFoundError
        Unknown name or version (the message lists what is registered).
    """
    from service.db import session_scope

    try:
        with session_scope(engine) as session:
            row = find_version(session, name, version)
    except GearNotFoundError:
        if version is not None or name not in bundled_gears():
            raise
        with session_scope(engine, write=True) as session:
            row = find_or_register_bundled(session, name)
    return row, load(row)


#: The former name of :func:`load_or_register_bundled`, for the route modules that still call it
#: (api/predictions.py, api/maps.py, api/runs.py, api/calibrations.py, being moved into use-case modules): remove
#: it with its last caller.
resolve_gear = load_or_register_bundled


@dataclass(frozen=True)
class Usage:
    """Which runs and calibrations use a gear version (ids, ascending)."""

    runs: list[int]
    calibrations: list[int]

    @property
    def used(self) -> bool:
        """True when anything refers to the version."""
        return bool(self.runs or self.calibrations)


def usage(session: Session, row: tables.Gear) -> Usage:
    """The runs and calibrations that reference ``row``."""
    runs = list(session.scalars(select(tables.Run.id).where(tables.Run.gear_id == row.id).order_by(tables.Run.id)))
    cals = list(session.scalars(select(tables.Calibration.id).where(tables.Calibration.gear_id == row.id)
                                .order_by(tables.Calibration.id)))
    return Usage(runs, cals)


def _ids(ids: Sequence[int], limit: int = 10) -> str:
    shown = ", ".join(map(str, ids[:limit]))
    return shown + (f", ... ({len(ids)} in all)" if len(ids) > limit else "")


def delete(session: Session, name: str, version: int) -> None:
    """Delete an unused version; the caller commits.

    Raises
    ------
    GearNotFoundError
        No such version.
    GearInUseError
        Runs or calibrations use it (the message names them).
    """
    lock_registry(session)
    row = find_version(session, name, version)
    used = usage(session, row)
    if used.used:
        parts = []
        if used.runs:
            parts.append(f"{len(used.runs)} run(s) ({_ids(used.runs)})")
        if used.calibrations:
            parts.append(f"{len(used.calibrations)} calibration(s) ({_ids(used.calibrations)})")
        raise GearInUseError(f"gear {name!r} version {version} is used by {' and '.join(parts)}: it cannot be "
                             "deleted (they refer to its exact content)", key="version")
    session.delete(row)
    session.flush()

