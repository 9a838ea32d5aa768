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

Modules: :mod:`~service.gears.errors` (the registry's errors), :mod:`~service.gears.validation` (name rule,
parsing and checking a gear file, reading a stored row), :mod:`~service.gears.registry` (register, versions,
look-ups, usage, delete), :mod:`~service.gears.views` (lists, form views, :func:`show`),
:mod:`~service.gears.describe` (the derived quantities) and :mod:`~service.gears.template` (a commented gear
file). Every public name is re-exported here: import from :mod:`service.gears`.
"""

from service.gears.describe import STIFFNESS_POINTS, derived
from service.gears.errors import (
    GearBusyError,
    GearConflictError,
    GearInUseError,
    GearNotFoundError,
    GearRegistryError,
    GearTooLargeError,
    InvalidGearError,
)
from service.gears.registry import (
    REGISTER_ATTEMPTS,
    REGISTRY_LOCK,
    Usage,
    delete,
    find_or_register_bundled,
    find_version,
    load_or_register_bundled,
    lock_registry,
    register,
    register_bundled,
    resolve_gear,
    usage,
    versions,
)
from service.gears.template import template
from service.gears.validation import MAX_GEAR_BYTES, NAME, NAME_PATTERN, check_name, check_usable, load, parse
from service.gears.views import GearSummary, count_gears, form_views, gear_names, list_gears, show, version_info

__all__ = [
    "MAX_GEAR_BYTES", "NAME", "NAME_PATTERN", "REGISTER_ATTEMPTS", "REGISTRY_LOCK", "STIFFNESS_POINTS",
    "GearBusyError", "GearConflictError", "GearInUseError", "GearNotFoundError", "GearRegistryError",
    "GearSummary", "GearTooLargeError", "InvalidGearError", "Usage",
    "check_name", "check_usable", "count_gears", "delete", "derived", "find_or_register_bundled", "find_version",
    "form_views", "gear_names", "list_gears", "load", "load_or_register_bundled", "lock_registry", "parse",
    "register", "register_bundled", "resolve_gear", "show", "template", "usage", "version_info", "versions",
]
