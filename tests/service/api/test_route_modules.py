"""The app serves every route module of service.api: a module with a ``router`` left out of
:data:`service.app.ROUTE_MODULES` would answer 404 for all its paths."""

from __future__ import annotations

import importlib
import pkgutil

from fastapi import APIRouter

import service.api
from service.app import ROUTE_MODULES


def test_every_module_with_a_router_is_listed_once() -> None:
    with_router = sorted(
        info.name for info in pkgutil.iter_modules(service.api.__path__)
        if isinstance(getattr(importlib.import_module(f"service.api.{info.name}"), "router", None), APIRouter))
    assert sorted(ROUTE_MODULES) == with_router
    assert len(set(ROUTE_MODULES)) == len(ROUTE_MODULES)
