"""The ``shimmylab`` command line.

Commands live in the modules of this package; each registers itself on :data:`service.cli.app.app`
when imported. Every module here is imported, so a new command group is a new file.
"""

from __future__ import annotations

import importlib
import pkgutil

from service.cli.app import app, run

for _mod in sorted(m.name for m in pkgutil.iter_modules(__path__)):
    if _mod != "app":
        importlib.import_module(f"{__name__}.{_mod}")


def main() -> None:
    """Console-script entry point."""
    run()


__all__ = ["app", "main"]
