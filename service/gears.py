"""The gear registry: gear files stored in the database, validated, immutable, addressed by name and version.

    from service.gears import find_version, load_or_register_bundled, register, show

    with session_scope(engine) as session:
        row, created = register(session, Path("my-gear.toml").read_text(), source="cli")
        row = find_version(session, "my-gear")       # the latest version (registered rows only)
        row = find_version(session, "my-gear", 1)    # exactly version 1
        info = show(session, "my-gear")              # versions, content, envelope, derived quantities
    row, gear = load_or_register_bundled(engine, "bench-uav")  # its own sessions; a bundled file registered

Rules:

- A gear file is validated by the schema of :mod:`calibration.gear` (every error names the key and the expected
  unit; a value of the wrong magnitude such as E = 210 is caught) and by the size limit
  (setting ``max_gear_bytes``) before anything is stored.
- Its identity is the sha256 of the exact text: the same content again is the existing row (``created``
  false); new content under an existing name becomes version N+1. Rows are never edited.
- The name is ``[gear] name`` of the file, else the name given with the upload (the file stem for the CLI and
  a multipart upload).
- Three look-ups, which differ in what they may do: :func:`find_version` reads the registered rows of an open
  session; :func:`find_or_register_bundled` also registers a bundled gear file (``data/gears/NAME.toml``) on
  first use, in a session that may write; :func:`load_or_register_bundled` does the same with its own sessions
  and returns the row with its parsed :class:`~calibration.gear.Gear`.
- A stored file keeps its exact text and hash. One written before the ``[envelope]`` key ``strut_length`` was
  renamed ``strut_outer_length`` is read under the new name (:func:`load`); a new registration with the old key
  is refused, naming the new one.
- A version that a run (``runs.gear_id``) or a calibration (``calibrations.gear_id``) uses cannot be deleted.
  Deleting an unused version removes the row; if it was the newest, the next registration of that name
  takes its number again (no run or calibration can have referred to it).
"""

from __future__ import annotations

import functools
import json
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any, ClassVar

import numpy as np
from sqlalchemy import Engine, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from calibration.errors import GearFileError, ShimmyError
from calibration.gear import (
    BENCH_SCHEMA,
    ENVELOPE_SCHEMA,
    GEAR_DIR,
    OPTIONAL,
    SCHEMA,
    SWITCHES,
    Gear,
    bending_inertia,
    bundled_gears,
    check_domain,
    contact_height,
    envelope,
    gear_from_dict,
    renamed_keys_read,
    strut_stiffness,
)
from service import tables
from service.errors import BusyError, ConflictError, NotFoundError, ServiceError

#: Default size limit of a gear file [bytes] (the setting ``max_gear_bytes``).
MAX_GEAR_BYTES = 256 * 1024
#: A gear name: letters, digits, ``_ . -``, starting with a letter or digit, at most 200 characters.
NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,199}"
#: :data:`NAME_PATTERN` compiled: ``NAME.fullmatch(name)`` says whether ``name`` can be a gear's name.
NAME = re.compile(NAME_PATTERN)
#: Strut lengths at which :func:`derived` tabulates the stiffness over the envelope's L1 range [-].
STIFFNESS_POINTS = 7


# --------------------------------------------------------------------------------------------- errors


class GearRegistryError(ServiceError):
    """A refused registry operation, with a stable ``code`` (the REST API maps the class to its HTTP status in
    :data:`service.api.errors.ERROR_STATUS`: this module knows none).

    Attributes
    ----------
    code : str
        Stable error code (``gear_not_found``, ``gear_in_use``, ``gear_conflict``, ``invalid_gear``,
        ``too_large``, ``gear_busy``).
    key : str | None
        The gear-file key at fault (invalid content), or the request field; also the error body's ``key``.
    field : str | None
        The error body's ``field``: ``key``, else ``file`` for invalid content and None otherwise.
    """

    code: ClassVar[str] = "invalid_gear"
    #: The ``field`` of an error without a ``key``: the file, for invalid content.
    field_without_key: ClassVar[str | None] = "file"

    def __init__(self, message: str, *, key: str | None = None, retry_after_s: int | None = None) -> None:
        super().__init__(message, field=key or self.field_without_key, retry_after_s=retry_after_s,
                         extra={"key": key})
        self.key = key


class InvalidGearError(GearRegistryError):
    """The gear file is not valid (not TOML, a missing or unknown key, a value out of range, too large)."""


class GearTooLargeError(InvalidGearError):
    """The gear file is over the size limit."""

    code: ClassVar[str] = "too_large"


class GearBusyError(GearRegistryError, BusyError):
    """Concurrent registrations kept taking the version first: the content is valid, retry shortly."""

    code: ClassVar[str] = "gear_busy"
    field_without_key: ClassVar[str | None] = None
    #: When to retry [s].
    RETRY_AFTER_S: ClassVar[int] = 1

    def __init__(self, message: str, *, key: str | None = None) -> None:
        super().__init__(message, key=key, retry_after_s=self.RETRY_AFTER_S)


class GearNotFoundError(GearRegistryError, NotFoundError, LookupError):
    """No such gear name or version."""

    code: ClassVar[str] = "gear_not_found"
    field_without_key: ClassVar[str | None] = None


class GearInUseError(GearRegistryError, ConflictError):
    """The version is used by runs or calibrations."""

    code: ClassVar[str] = "gear_in_use"
    field_without_key: ClassVar[str | None] = None


class GearConflictError(GearRegistryError, ConflictError):
    """The same content is registered under another name."""

    code: ClassVar[str] = "gear_conflict"
    field_without_key: ClassVar[str | None] = None


# --------------------------------------------------------------------------------------------- parsing


def check_name(name: str) -> str:
    """``name`` if it is a valid gear name (:data:`NAME_PATTERN`), else :class:`InvalidGearError` (key ``name``)."""
    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise InvalidGearError(f"gear name {str(name)[:200]!r}: expected 1-200 letters, digits, '_', '.' or '-', "
                               "starting with a letter or digit", key="name")
    return name


def parse(text: str | bytes, *, name: str | None = None, default_name: str | None = None, source: str = "<upload>",
          max_bytes: int = MAX_GEAR_BYTES) -> Gear:
    """Validate a gear file's text without storing it.

    Parameters
    ----------
    text : str or bytes
        The TOML text (bytes must be UTF-8).
    name : str, optional
        The gear's name, given explicitly: a different ``[gear] name`` in the file is an error.
    default_name : str, optional
        The name when the file has no ``[gear] name`` and ``name`` is not given (e.g. the file stem).
    source : str
        Shown in the error messages (file name or ``<upload>``).
    max_bytes : int
        Size limit [bytes].

    Raises
    ------
    InvalidGearError
        Naming the key at fault (``key`` "" when the file as a whole is bad) and what is expected.
    """
    size = len(text.encode("utf-8") if isinstance(text, str) else text)
    if size > max_bytes:
        raise GearTooLargeError(f"{source}: the gear file is {size:,} bytes; the limit is {max_bytes:,} bytes "
                                "(setting SHIMMYLAB_MAX_GEAR_BYTES; a commented gear file is about 5 kB)", key="file")
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InvalidGearError(f"{source}: not UTF-8 text ({exc.reason} at byte {exc.start}); expected a TOML "
                                   "gear file", key="") from None
    if "\x00" in text:
        raise InvalidGearError(f"{source}: not valid TOML: NUL character at offset {text.index(chr(0))}", key="")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InvalidGearError(f"{source}: not valid TOML: {exc}", key="") from None
    except RecursionError:
        raise InvalidGearError(f"{source}: not valid TOML for a gear file: arrays or tables nested too deeply",
                               key="") from None
    meta = data.get("gear", {})
    file_name = meta.get("name") if isinstance(meta, Mapping) else None
    if isinstance(file_name, str) and name is not None and file_name != name:
        raise InvalidGearError(f"{source}: [gear] name = {file_name!r} differs from the name given, {name!r}; "
                               "leave one out", key="name")
    chosen = None if file_name is not None else (name or default_name)
    if file_name is None and chosen is None:
        raise InvalidGearError(f"{source}: missing key [gear] name (text: the gear's name, e.g. \"my-gear\")",
                               key="name")
    if chosen is not None:
        check_name(chosen)
    try:
        gear = gear_from_dict(data, name=chosen, source=source, text=text)
    except GearFileError as exc:
        raise InvalidGearError(str(exc), key=exc.key) from None
    check_name(gear.name)
    check_usable(gear)
    return gear


#: Condition field of :func:`calibration.gear.check_domain` -> the gear-file key that sets its nominal value.
_NOMINAL_KEY = {"strut_outer_length": "L1", "speed": "speed", "load": "load", "p_L": "p_L", "p_R": "p_R"}


def _non_finite(value: Any, path: str = "") -> str | None:
    """The path of the first non-finite float in a JSON-like tree, or None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else path
    if isinstance(value, Mapping):
        items = value.items()
    elif isinstance(value, list | tuple):
        items = enumerate(value)
    else:
        return None
    for k, v in items:
        found = _non_finite(v, f"{path}.{k}" if path else str(k))
        if found is not None:
            return found
    return None


def check_usable(gear: Gear) -> dict[str, Any]:
    """Evaluate ``gear`` at its own nominal condition, as every later use will: the condition within the model's
    physical domain (:func:`calibration.gear.check_domain`: bounds and the tyre law F_zi < k_vi R / 2.25), and
    the :func:`derived` quantities (strut stiffness, nominal modes) finite.

    Returns
    -------
    dict
        The :func:`derived` quantities.

    Raises
    ------
    InvalidGearError
        Naming the key whose value makes the gear unusable (``""`` when no single key is to blame).
    """
    violations = check_domain(gear, {})
    if violations:
        v = violations[0]
        raise InvalidGearError(f"{gear.source}: the gear's nominal condition is outside the model's domain: "
                               f"{v.message}", key=_NOMINAL_KEY.get(v.field, v.field))
    try:
        out = derived(gear)
    except (ShimmyError, ArithmeticError, np.linalg.LinAlgError) as exc:
        raise InvalidGearError(f"{gear.source}: the model cannot be evaluated at the gear's nominal condition: "
                               f"{exc}", key=getattr(exc, "field", None) or getattr(exc, "key", None) or "") from None
    bad = _non_finite(out)
    if bad is not None:
        raise InvalidGearError(f"{gear.source}: the derived quantity {bad} is not finite at the gear's nominal "
                               "condition; check the inertias, stiffnesses and damping of the file", key="")
    return out


def load(row: tables.Gear) -> Gear:
    """The :class:`~calibration.gear.Gear` of a stored row (its exact text; source ``db:gear/NAME@vN``); a file
    stored before an ``[envelope]`` key was renamed is read under the new name
    (:func:`calibration.gear.renamed_keys_read`), its text and hash unchanged."""
    return gear_from_dict(renamed_keys_read(tomllib.loads(row.content)), name=row.name,
                          source=f"db:gear/{row.name}@v{row.version}", text=row.content)


# --------------------------------------------------------------------------------------------- registry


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


# --------------------------------------------------------------------------------------------- views


@dataclass(frozen=True)
class GearSummary:
    """One registered gear name: its latest version and how many versions are stored."""

    name: str
    latest_version: int
    n_versions: int
    sha256: str
    description: str
    created_at: datetime | None

    def as_dict(self) -> dict[str, Any]:
        """JSON shape."""
        return {"name": self.name, "latest_version": self.latest_version, "n_versions": self.n_versions,
                "sha256": self.sha256, "description": self.description,
                "created_at": self.created_at.isoformat() if self.created_at else None}


def _description(row: tables.Gear) -> str:
    return _description_of(row.sha256, row.content)


@functools.lru_cache(maxsize=4096)
def _description_of(sha256: str, content: str) -> str:
    """The ``[gear] description`` of a stored content, parsed once per content and process (it never changes)."""
    try:
        meta = tomllib.loads(content).get("gear", {})
        return str(meta.get("description", "")) if isinstance(meta, Mapping) else ""
    except tomllib.TOMLDecodeError:  # pragma: no cover - stored rows were validated
        return ""


def _latest_rows(session: Session) -> Any:
    """The query of each name's latest version, by name."""
    g = tables.Gear
    latest = select(g.name, func.max(g.version).label("v")).group_by(g.name).subquery()
    return select(g).join(latest, (g.name == latest.c.name) & (g.version == latest.c.v)).order_by(g.name)


def count_gears(session: Session) -> int:
    """Registered gear names [-]."""
    return int(session.scalar(select(func.count(func.distinct(tables.Gear.name)))) or 0)


def gear_names(session: Session) -> list[str]:
    """Every registered gear name, sorted (one query; nothing parsed)."""
    return list(session.scalars(select(tables.Gear.name).distinct().order_by(tables.Gear.name)))


def list_gears(session: Session, *, limit: int | None = None, offset: int = 0) -> list[GearSummary]:
    """The registered gear names with their latest version, by name: all of them, or the page ``limit`` names
    from ``offset``. Nothing is derived from the gear files (their description is read from the TOML)."""
    g = tables.Gear
    query = _latest_rows(session)
    if limit is not None:
        query = query.limit(limit).offset(offset)
    elif offset:
        query = query.offset(offset)
    rows = session.scalars(query).all()
    names = [r.name for r in rows]
    counts = dict(session.execute(select(g.name, func.count()).where(g.name.in_(names)).group_by(g.name))
                  .tuples().all()) if names else {}
    return [GearSummary(r.name, r.version, int(counts.get(r.name, 1)), r.sha256, _description(r), r.created_at)
            for r in rows]


@functools.lru_cache(maxsize=4096)
def _form_view(sha256: str, name: str, version: int, content: str) -> dict[str, Any]:
    row = tables.Gear(name=name, version=version, sha256=sha256, content=content)
    gear = load(row)
    values = {**{k: gear.params.get(k) for k in ("load", "p_L", "p_R", "L1")},
              **{k: gear.bench.get(k) for k in ("z_m", "rim_radius", "mains_frequency")}}
    return {"envelope": envelope(gear).as_dict(),
            "defaults": {k: float(v) for k, v in values.items() if isinstance(v, int | float)}}


def form_views(session: Session) -> dict[str, dict[str, Any]]:
    """For the dashboard's forms, each gear's latest version: its envelope (:func:`calibration.gear.envelope`,
    as a dict) and its default condition and bench values (``defaults``: load, p_L, p_R, L1, z_m, rim_radius,
    mains_frequency, the ones the file states). Parsed once per content and process (a version's content never
    changes); no model is evaluated."""
    out = {}
    for row in session.scalars(_latest_rows(session)):
        view = _form_view(row.sha256, row.name, row.version, row.content)
        out[row.name] = {"envelope": view["envelope"], "defaults": dict(view["defaults"])}
    return out


def derived(gear: Gear) -> dict[str, Any]:
    """Quantities derived from a gear file: strut stiffness over the envelope's L1 range, the nominal modes.

    - ``strut``: K_phi [N/m, used as N m/rad] and K_theta [N m/rad] by Eqs. (19)-(20), the contact height
      H(L1) [m] and the bending inertia I_phi(L1) [kg m^2] (BENCH.md section 1.2) at :data:`STIFFNESS_POINTS`
      strut lengths evenly spaced over the envelope's ``strut_outer_length`` range, and at the nominal L1.
    - ``nominal_modes``: eigenvalues [1/s] and shimmy modes (frequency [Hz], damping ratio [-], torsional
      fraction [-]) of the linearisation at straight rolling (MODEL.md section 7) at the gear's default
      condition (nominal L1, speed, load, pressures) and default variant.
    """
    from calibration.model import model_parameters
    from calibration.stability import modes

    p = gear.params
    env = envelope(gear)
    rng = env["strut_outer_length"]
    lengths = np.unique(np.append(np.linspace(rng.lo, rng.hi, STIFFNESS_POINTS), p["L1"]))
    k_phi, k_theta = strut_stiffness(gear, lengths)
    H = contact_height(p["H"], p["dH_dL1"], p["L1"], lengths)
    I_phi = bending_inertia(p["I_phi"], p["m_low"], p["m_tube"], H, lengths)
    condition = {"strut_outer_length": p["L1"], "speed": p["speed"], "load": p["load"], "p_L": p["p_L"],
                 "p_R": p["p_R"]}
    point = modes(model_parameters(gear)).point()
    return {
        "strut": [{"strut_outer_length": float(L), "K_phi": float(kp), "K_theta": float(kt), "H": float(h),
                   "I_phi": float(i), "nominal": bool(L == p["L1"])}
                  for L, kp, kt, h, i in zip(lengths, k_phi, k_theta, H, I_phi, strict=True)],
        "nominal_condition": condition,
        "variant": gear.variant,
        "nominal_modes": point,
    }


def version_info(session: Session, row: tables.Gear) -> dict[str, Any]:
    """One version: number, hash, when, by whom, and what uses it."""
    used = usage(session, row)
    return {"version": row.version, "sha256": row.sha256, "source": row.source,
            "created_at": row.created_at.isoformat() if row.created_at else None,
            "runs": len(used.runs), "calibrations": len(used.calibrations)}


def show(session: Session, name: str, version: int | None = None) -> dict[str, Any]:
    """Everything about a gear: every version, and for the latest (or ``version``) the content, the
    envelope (:func:`calibration.gear.envelope`) and the :func:`derived` quantities.

    Raises
    ------
    GearNotFoundError
        Unknown name or version.
    """
    row = find_version(session, name, version)
    gear = load(row)
    return {
        "name": row.name,
        "version": row.version,
        "latest_version": max(r.version for r in versions(session, name)),
        "sha256": row.sha256,
        "description": gear.description,
        "variant": gear.variant,
        "source": row.source,
        "created_at": row.created_at.isoformat() if row.created_at else None,
        "content": row.content,
        "versions": [version_info(session, r) for r in versions(session, name)],
        "envelope": envelope(gear).as_dict(),
        "derived": derived(gear),
    }


# --------------------------------------------------------------------------------------------- template


def _toml_value(value: Any) -> str:
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    v = float(value)
    text = f"{v:.12g}"
    return text if float(text) == v else repr(v)


def template(gear: Gear, name: str = "my-gear") -> str:
    """A commented gear file with ``gear``'s values under a new ``name``: every key with its unit and meaning,
    the envelope (declared, or the derived default commented out with its rule), switches and bench.

    The output validates to the same parameters as ``gear`` (:func:`calibration.gear.gear_from_dict`).
    """
    check_name(name)
    w = max(len(k) for k in [*SCHEMA, *BENCH_SCHEMA, *SWITCHES, *ENVELOPE_SCHEMA]) + 3

    def line(key: str, value: Any, comment: str, commented: bool = False) -> str:
        text = f"{key} = {_toml_value(value)}"
        return f"{'# ' if commented else ''}{text:<{w + 14}} # {comment}"

    out = [
        f"# {name}.toml -- a gear file for shimmylab, made by `shimmylab gears new --from {gear.name}`.",
        f"# The values are those of {gear.name}: replace them with your gear's. SI units throughout (m, kg, s, N, Pa,",
        "# rad).",
        "# Every key is required unless marked optional. Keys are unique across sections. Register the file with",
        "# `shimmylab gears add FILE` or `curl -X POST --data-binary @FILE -H 'Content-Type: application/toml' "
        ".../api/v1/gears`.",
        "",
        "[gear]",
        line("name", name, "gear name: letters, digits, _ . -"),
        line("description", f"(describe your gear; made from {gear.name})", "free text"),
        line("variant", gear.variant, "default model variant: paper | printed | physical (MODEL.md section 4)"),
    ]
    section = None
    for key, spec in SCHEMA.items():
        if spec.section != section:
            section = spec.section
            out += ["", f"[{section}]"]
        optional = f"optional, default {OPTIONAL[key]:g}; " if key in OPTIONAL else ""
        hint = f"; expected {spec.scale_hint}" if spec.scale_hint and spec.scale_hint != spec.unit else ""
        out.append(line(key, gear.params[key], f"{spec.unit}, {optional}{spec.meaning}{hint}"))
    env = envelope(gear)
    out += ["", "[envelope]                   # optional: valid range [lo, hi] of the conditions; a key left out "
                "gets the derived default"]
    for key, spec in ENVELOPE_SCHEMA.items():
        r = env[key]
        rule = f"as declared by {gear.name}" if r.declared else r.rule
        out.append(line(key, [r.lo, r.hi], f"{spec.unit}, {spec.meaning}; {rule}", commented=not r.declared))
    out += ["", "[switches]                   # optional: overrides of the variant's switches (MODEL.md section 4)"]
    for key, meaning in SWITCHES.items():
        value = gear.switches.get(key, gear.switch_values()[key])
        out.append(line(key, value, meaning, commented=key not in gear.switches))
    if gear.bench:
        out += ["", "[bench]                      # optional: the flywheel bench (BENCH.md sections 2-3)"]
        for key, spec in BENCH_SCHEMA.items():
            if key in gear.bench:
                out.append(line(key, gear.bench[key], f"{spec.unit}, {spec.meaning}"))
    return "\n".join(out) + "\n"
