"""Helpers of the CLI tests (imported by the test modules)."""

from __future__ import annotations

import subprocess


def assert_one_clear_error(out: subprocess.CompletedProcess) -> None:
    """The command failed with one line on stderr, starting ``error:``, and no traceback."""
    assert out.returncode != 0, out.stdout
    assert "Traceback" not in out.stderr, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), out.stderr
