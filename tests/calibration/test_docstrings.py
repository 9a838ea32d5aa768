"""Docstrings of the science layer, in the style of python-control's docstring test.

The rule, for every public callable of ``calibration/`` -- a module-level function or class defined in
the module and listed in ``__all__`` (or, without ``__all__``, not starting with ``_``), and every public
method or property defined in such a class:

1. it has a docstring;
2. every parameter of its signature (but ``self``/``cls``) is documented: in the numpydoc ``Parameters``
   section when the docstring has one (``name : type`` or ``name1, name2 : type``), else named anywhere in
   the docstring as a word (a name shorter than 3 characters as the literal ````x````);
3. every quantity parameter -- annotated ``float``, an array (``np.ndarray``, ``ArrayLike``, ``NDArray``) or
   a tuple/sequence of floats, optionally ``| None`` -- carries its unit in brackets, ``[m/s]`` or ``[-]``
   for a pure number: inside its ``Parameters`` entry, or else on a docstring line that names it.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
from collections.abc import Callable, Iterator

import numpy as np  # noqa: F401 -- annotations of the checker's own test functions
import pytest

import calibration

MODULES = sorted(m.name for m in pkgutil.walk_packages(calibration.__path__, "calibration."))

_QUANTITY = re.compile(
    r"(float|(np\.|numpy\.)?ndarray|(npt\.)?ArrayLike|(npt\.)?NDArray\[.*\]"
    r"|(tuple|Sequence|list)\[float(, ?float)*(, ?\.\.\.)?\])")
_UNIT = re.compile(r"\[[^\[\]\n]+\]")
_SECTION = re.compile(r"^\s*(\w[\w ]*)\n\s*-{3,}\s*$", re.M)


def _public_names(module: object) -> list[str]:
    names = getattr(module, "__all__", None)
    if names is None:
        names = [n for n in vars(module) if not n.startswith("_")]
    return [n for n in names if getattr(getattr(module, n), "__module__", None) == module.__name__
            and (inspect.isfunction(getattr(module, n)) or inspect.isclass(getattr(module, n)))]


def _callables(module_name: str) -> Iterator[tuple[str, Callable | property]]:
    module = importlib.import_module(module_name)
    for name in _public_names(module):
        obj = getattr(module, name)
        yield f"{module_name}.{name}", obj
        if inspect.isclass(obj):
            for attr, member in vars(obj).items():
                if attr.startswith("_"):
                    continue
                if isinstance(member, staticmethod | classmethod):
                    member = member.__func__
                if inspect.isfunction(member) or isinstance(member, property):
                    yield f"{module_name}.{name}.{attr}", member


def _parameters(obj: Callable) -> list[tuple[str, str]]:
    """(name, annotation text) of the documented parameters of a function (``self``/``cls`` left out)."""
    out = []
    for p in inspect.signature(obj).parameters.values():
        if p.name in ("self", "cls"):
            continue
        ann = p.annotation if isinstance(p.annotation, str) else inspect.formatannotation(p.annotation)
        out.append((p.name, "" if p.annotation is inspect.Parameter.empty else ann))
    return out


def _parameters_section(doc: str) -> dict[str, str] | None:
    """Parameter name -> its entry (type line and description) of the numpydoc Parameters section."""
    sections = list(_SECTION.finditer(doc))
    for i, m in enumerate(sections):
        if m.group(1).strip() not in ("Parameters", "Other Parameters"):
            continue
        body = doc[m.end(): sections[i + 1].start() if i + 1 < len(sections) else len(doc)]
        lines = body.splitlines()
        indents = [len(ln) - len(ln.lstrip()) for ln in lines if ln.strip()]
        base = min(indents) if indents else 0
        entries: dict[str, str] = {}
        keys: list[str] = []
        for ln in lines:
            if ln.strip() and len(ln) - len(ln.lstrip()) == base:
                keys = [n.strip().lstrip("*") for n in re.split(r"\s+:(?:\s|$)", ln.strip())[0].split(",")]
                entries.update(dict.fromkeys(keys, ln))
            elif keys:
                for k in keys:
                    entries[k] += "\n" + ln
        return entries
    return None


def _problems(qualname: str, obj: Callable | property) -> list[str]:
    doc = inspect.getdoc(obj.fget if isinstance(obj, property) else obj)
    if not doc or not doc.strip():
        return [f"{qualname}: no docstring"]
    if isinstance(obj, property) or inspect.isclass(obj):
        return []  # a class documents its constructor arguments as Attributes/Parameters; not checked here
    out = []
    section = _parameters_section(doc)
    for name, ann in _parameters(obj):
        if section is not None:
            entry = section.get(name)
            if entry is None:
                out.append(f"{qualname}: parameter {name!r} missing from its Parameters section")
                continue
        else:
            # A short name (``s``, ``n``, ``A``) counts only as a literal, a longer one as a word too.
            word = rf"``{re.escape(name)}``" if len(name) < 3 else rf"(?<![\w.]){re.escape(name)}(?!\w)"
            lines = [ln for ln in doc.splitlines() if re.search(word, ln)]
            if not lines:
                out.append(f"{qualname}: parameter {name!r} not named in the docstring")
                continue
            entry = "\n".join(lines)
        bare = re.sub(r"\s*\|\s*None\b|\bNone\s*\|\s*", "", ann).strip()
        if _QUANTITY.fullmatch(bare) and not _UNIT.search(entry):
            out.append(f"{qualname}: quantity parameter {name!r} ({ann}) has no [unit] (or [-]) in its description")
    return out


def _checked(module_name: str) -> list[str]:
    return [p for qualname, obj in _callables(module_name) for p in _problems(qualname, obj)]


@pytest.mark.parametrize("module_name", MODULES)
def test_public_callables_are_documented_with_units(module_name):
    problems = _checked(module_name)
    assert not problems, "\n".join(problems)


def test_the_checker_finds_what_it_should():
    def undocumented(x: float) -> float:
        return x

    def no_unit(speed: float, n: int) -> float:
        """Something of ``speed``, ``n`` times."""
        return speed * n

    def numpydoc(speed: float, tyre: str, lengths: np.ndarray | None = None, lo: float = 0, hi: float = 1,
                 step: float = 1) -> float:
        """Something.

        Parameters
        ----------
        speed : float
            Rolling speed.
        lengths : numpy.ndarray, optional
            L1 [m].
        lo, hi :
            Bounds [N].
        step : float
            In box units.
        """
        return speed

    def good(speed: float, ratios: tuple[float, float], label: str) -> float:
        """Something at ``speed`` [m/s] with ``ratios`` [-], named ``label``."""
        return speed

    assert _problems("f", undocumented) == ["f: no docstring"]
    assert _problems("f", no_unit) == ["f: quantity parameter 'speed' (float) has no [unit] (or [-]) in its "
                                       "description"]
    assert _problems("f", numpydoc) == [
        "f: quantity parameter 'speed' (float) has no [unit] (or [-]) in its description",
        "f: parameter 'tyre' missing from its Parameters section",
        "f: quantity parameter 'step' (float) has no [unit] (or [-]) in its description"]
    assert _problems("f", good) == []
