"""The layering rules of the code base, checked from the source files (no import of the app).

- ``calibration/`` (the science) never imports ``service/``; the modules of ``calibration/features/`` (the
  model-free measurement definitions) import nothing of ``calibration/`` but ``errors``, ``_numbers`` and
  each other.
- No import cycle among the modules of ``calibration/`` and ``service/`` (function-level imports count).
- Routes and pages are thin adapters: at most :data:`MAX_ADAPTER_QUERIES` database queries in
  ``service/api/`` and ``service/web/`` together; ``service/web/`` imports nothing of ``service.api`` but its
  dependencies (``service.api.deps``).
- No domain module (``calibration/``, ``service/`` outside ``api/``, ``web/``, ``app.py`` and the client)
  knows an HTTP status: the statuses live in one table, ``service.api.errors.ERROR_STATUS``.
- No file of ``service/`` is longer than :data:`MAX_SERVICE_LINES` lines.
- The code says what it does, not which ticket asked for it: no "issue N" or "item N" references.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Database queries allowed in the REST routes and dashboard pages together (the health check's own).
MAX_ADAPTER_QUERIES = 5
#: Longest file of ``service/`` [lines].
MAX_SERVICE_LINES = 450


def _py_files(*folders: str) -> list[Path]:
    return sorted(p for f in folders for p in (ROOT / f).rglob("*.py"))


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> Iterator[str]:
    """The absolute names of every module ``path`` imports, at any depth of the file (relative imports resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = _module_name(path) if path.name == "__init__.py" else _module_name(path).rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            yield base
            yield from (f"{base}.{a.name}" for a in node.names)


def _graph(*folders: str) -> dict[str, set[str]]:
    files = _py_files(*folders)
    names = {_module_name(p) for p in files}
    graph: dict[str, set[str]] = {}
    for p in files:
        me = _module_name(p)
        # a package re-exporting its own modules is no cycle: edges from a package to its descendants are left out
        graph[me] = {n for n in _imports(p) if n in names and n != me and not n.startswith(me + ".")}
    return graph


def test_science_never_imports_the_service() -> None:
    offenders = {m: sorted(d for d in deps if d.startswith("service"))
                 for m, deps in _graph("calibration", "service").items() if m.startswith("calibration")}
    assert not {m: d for m, d in offenders.items() if d}


def test_feature_code_is_model_free() -> None:
    allowed = ("calibration.features", "calibration.errors", "calibration._numbers")
    graph = _graph("calibration")
    offenders = {m: sorted(d for d in deps if not d.startswith(allowed) and d != "calibration")
                 for m, deps in graph.items() if m.startswith("calibration.features")}
    assert graph.keys() >= {"calibration.features"}
    assert not {m: d for m, d in offenders.items() if d}


def test_no_import_cycles() -> None:
    graph = _graph("calibration", "service")
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not cycles


_QUERY = re.compile(r"\bselect\(|\bsession\.(execute|scalars|scalar|get|query)\(")


def test_routes_and_pages_hold_almost_no_sql() -> None:
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in _py_files("service/api", "service/web")
            for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if _QUERY.search(line)]
    assert len(hits) <= MAX_ADAPTER_QUERIES, hits


def test_pages_use_no_route_module() -> None:
    graph = _graph("service")
    offenders = {m: sorted(d for d in deps if d.startswith("service.api") and d != "service.api.deps")
                 for m, deps in graph.items() if m.startswith("service.web")}
    assert not {m: d for m, d in offenders.items() if d}


_ADAPTERS = ("service/api/", "service/web/", "service/app.py", "service/client.py")
_STATUS = re.compile(r"\b(status(_code)?\s*=\s*[1-5]\d\d\b|HTTP_\d{3}|HTTPException)")


def test_no_http_status_in_domain_modules() -> None:
    hits = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}" for p in _py_files("calibration", "service")
            if not str(p.relative_to(ROOT)).startswith(_ADAPTERS)
            for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if _STATUS.search(line)]
    assert not hits


@pytest.mark.parametrize("path", _py_files("service"), ids=lambda p: str(p.relative_to(ROOT)))
def test_service_files_stay_short(path: Path) -> None:
    lines = len(path.read_text(encoding="utf-8").splitlines())
    assert lines <= MAX_SERVICE_LINES, f"{path.relative_to(ROOT)}: {lines} lines"


_TICKET = re.compile(r"\b(issue|item)s? #?\d+", re.I)


def test_code_cites_no_tickets() -> None:
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in _py_files("calibration", "service", "tests", "benchmarks",
                                                            "migrations")
            if p.name != "test_architecture.py"
            for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if _TICKET.search(line)]
    assert not hits
