#!/usr/bin/env python3
"""The project's two commands, with all set-up included.

    python3 tasks.py main    # set up, then run the main job
    python3 tasks.py test    # set up, then run the whole test suite

Set-up: a virtual environment in ./.venv with the project installed (editable, with the dev extras).
It is (re)installed only when pyproject.toml changed since the last install. Only the standard
library is used here, so this file runs on a bare Python 3.11.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
STAMP = VENV / ".shimmylab-installed"


def _python() -> Path:
    return BIN / ("python.exe" if os.name == "nt" else "python")


def ensure_env() -> None:
    """Create .venv and install the project into it when pyproject.toml changed."""
    if sys.version_info < (3, 11):  # noqa: UP036 -- this file runs before the venv exists
        sys.exit(f"shimmylab needs Python >= 3.11; this is {sys.version.split()[0]}")
    want = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if STAMP.exists() and STAMP.read_text().strip() == want and _python().exists():
        return
    if not _python().exists():
        print("[tasks] creating virtual environment in .venv", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    print("[tasks] installing shimmylab and its dependencies (first run only)", flush=True)
    pip = [str(_python()), "-m", "pip", "--disable-pip-version-check"]
    subprocess.run([*pip, "install", "-q", "--upgrade", "pip"], check=True)
    subprocess.run([*pip, "install", "-q", "-e", f"{ROOT}[dev]"], check=True)
    STAMP.write_text(want)


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in {"main", "test", "env"}:
        print(__doc__)
        return 2
    ensure_env()
    cmd, rest = argv[0], argv[1:]
    if cmd == "env":
        return 0
    if cmd == "test":
        args = [str(_python()), "-m", "pytest", "-n", "2", "-q", *rest]
    else:
        args = [str(BIN / "shimmylab"), "serve", *rest]
    return subprocess.call(args, cwd=ROOT)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
