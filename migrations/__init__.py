"""Alembic scripts of shimmylab, installed as the resource package ``shimmylab_migrations`` (pyproject.toml
maps this directory to it); :data:`service.migrate.MIGRATIONS_DIR` finds them through
:mod:`importlib.resources`. See README.md."""
