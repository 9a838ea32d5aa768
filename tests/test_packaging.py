"""Packaging: every imported third-party module is a declared dependency, every package of the source tree is
in the wheel, and the wheel installed (not editable) into a fresh venv runs ``shimmylab db upgrade`` and
``shimmylab modes`` from outside the source tree, with the gear files, the bench data and the migrations
found as installed package data."""

from __future__ import annotations

import ast
import importlib.metadata as md
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
#: Source trees of the distribution (code imported at run time).
CODE = ("calibration", "service", "migrations")
FIRST_PARTY = {"calibration", "service", "shimmylab_data", "shimmylab_migrations"}
#: What the wheel build needs of the source tree.
BUILD_INPUTS = ("pyproject.toml", "README.md", "calibration", "service", "data", "migrations")


def _normalise(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _imported_top_level_modules() -> dict[str, set[str]]:
    """Top-level module -> files importing it, for every absolute import (function-level ones included)."""
    found: dict[str, set[str]] = {}
    for root in CODE:
        for path in (ROOT / root).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                else:
                    continue
                for name in names:
                    top = name.split(".")[0]
                    if top not in sys.stdlib_module_names and top not in FIRST_PARTY:
                        found.setdefault(top, set()).add(str(path.relative_to(ROOT)))
    return found


def test_every_imported_distribution_is_declared():
    declared = {_normalise(re.split(r"[\s<>=!~;\[]", req, maxsplit=1)[0])
                for req in PYPROJECT["project"]["dependencies"]}
    providers = md.packages_distributions()
    missing = {}
    for module, files in _imported_top_level_modules().items():
        dists = {_normalise(d) for d in providers.get(module, [])}
        assert dists, f"module {module!r} (imported by {sorted(files)}) is not installed"
        if not dists & declared:
            missing[module] = (sorted(dists), sorted(files))
    assert not missing, f"imported but not declared in pyproject.toml [project] dependencies: {missing}"


def test_every_package_of_the_source_tree_is_in_the_wheel():
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    in_tree = {".".join(p.parent.relative_to(ROOT).parts) for root in ("calibration", "service")
               for p in (ROOT / root).rglob("__init__.py")}
    assert in_tree - listed == set(), "add these packages to [tool.setuptools] packages in pyproject.toml"


def _run(args: list[str], cwd: Path, env: dict[str, str] | None = None, timeout: float = 300) -> str:
    r = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{args} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}"
    return r.stdout


@pytest.mark.slow
def test_wheel_installs_and_runs_outside_the_source_tree(tmp_path):
    # Build from a copy, so that the build leaves nothing (build/, *.egg-info) in the source tree.
    src = tmp_path / "src"
    src.mkdir()
    for name in BUILD_INPUTS:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(ROOT / name, src / name)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check"]
    # With build isolation: pyproject's build requirements (setuptools >= 77) are fetched (pip caches them).
    _run([*pip, "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"), str(src)], tmp_path)
    (wheel,) = (tmp_path / "dist").glob("shimmylab-*.whl")

    # A fresh venv whose dependencies resolve from this interpreter's site-packages, appended after its own
    # (a .pth line adds the directory only: its .pth files, e.g. an editable install's finder, do not run).
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp_path)
    bindir = venv / ("Scripts" if os.name == "nt" else "bin")
    python = bindir / ("python.exe" if os.name == "nt" else "python")
    site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     tmp_path).strip())
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "_shimmylab_test_deps.pth").write_text("\n".join(sorted(deps)) + "\n")
    # --ignore-installed: the shimmylab of the dependencies' environment is not ours to uninstall.
    _run([*pip, "--python", str(python), "install", "-q", "--no-deps", "--no-index", "--ignore-installed",
          str(wheel)], tmp_path)

    work = tmp_path / "elsewhere"  # not the source tree, which must not be importable
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["SHIMMYLAB_DATABASE_URL"] = f"sqlite:///{work / 'shimmylab.db'}"
    env["NUMBA_DISABLE_JIT"] = "1"  # what is tested is the installation: no cold compile of the model here
    shimmylab = str(bindir / "shimmylab")

    where = _run([str(python), "-c", "import json, calibration.gear as g, service, service.bootstrap as b, "
                  "service.migrate as m; print(json.dumps([service.__file__, str(g.GEAR_DIR), str(b.BENCH_DIR), "
                  "str(m.MIGRATIONS_DIR), g.bundled_gears(), sorted(p.name for p in b.BENCH_DIR.iterdir())]))"],
                 work, env)
    import json

    service_file, gear_dir, bench_dir, migrations_dir, gears, bench_files = json.loads(where)
    for path in (service_file, gear_dir, bench_dir, migrations_dir):
        assert Path(path).resolve().is_relative_to(site.resolve()), f"{path} is not from the installed wheel"
    assert gears == sorted(p.stem for p in (ROOT / "data" / "gears").glob("*.toml"))
    assert bench_files == sorted(p.name for p in (ROOT / "data" / "bench").iterdir())
    # the dashboard's templates and static files (icon included) are in the wheel
    web = json.loads(_run([str(python), "-c", "import json, pathlib, service.web as w; d = pathlib.Path(w.__file__)"
                           ".parent; print(json.dumps({k: sorted(p.name for p in (d / k).iterdir()) for k in "
                           "('static', 'templates')}))"], work, env))
    src = ROOT / "service" / "web"
    assert web == {k: sorted(p.name for p in (src / k).iterdir() if p.suffix in (".js", ".css", ".svg", ".html"))
                   for k in ("static", "templates")}

    out = _run([shimmylab, "db", "upgrade"], work, env)
    heads = sorted(p.name.split("_")[0] for p in (ROOT / "migrations" / "versions").glob("*.py"))
    assert f"-> {heads[-1]}" in out, out
    out = _run([shimmylab, "modes", "--json"], work, env)
    assert json.loads(out)["eigenvalues"], out
