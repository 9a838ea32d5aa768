"""Helpers of the CLI tests (imported by the test modules)."""

from __future__ import annotations

import subprocess
import sys

import pytest


def run_main(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int | str | None, str]:
    """Run ``shimmylab ARGV`` in this process (the console script's ``main``), which must exit; its exit code and
    its stderr."""
    from service.cli import main

    saved = sys.argv
    sys.argv = ["shimmylab", *argv]
    try:
        with pytest.raises(SystemExit) as exit_:
            main()
    finally:
        sys.argv = saved
    return exit_.value.code, capsys.readouterr().err


def assert_one_clear_error(out: subprocess.CompletedProcess) -> None:
    """The command failed with one line on stderr, starting ``error:``, and no traceback."""
    assert out.returncode != 0, out.stdout
    assert "Traceback" not in out.stderr, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), out.stderr
