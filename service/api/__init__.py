"""The REST API's routers, one module per resource.

:func:`service.app.create_app` includes every module of this package that defines a module-level
``router`` (a :class:`fastapi.APIRouter`) under the prefix ``/api/v1``; a module that also defines
``root_router`` gets those routes at the root as well (``/health``). Shared dependencies are in
:mod:`service.api.deps`, the JSON error bodies in :mod:`service.api.errors`.
"""
