"""procrastinate's job-queue schema, in a PostgreSQL schema of its own; nothing on SQLite.

procrastinate keeps its queue in PostgreSQL tables, types and functions (``procrastinate_jobs``,
``procrastinate_workers``, ...). They are created here, from the installed procrastinate's own schema SQL
(``procrastinate.schema.SchemaManager.get_schema()``), inside a PostgreSQL schema of their own,
``procrastinate``, so that:

- the application schema (``public``) stays exactly the SQLAlchemy models (the models-match-migrations
  test compares the default schema only);
- downgrade is one ``DROP SCHEMA procrastinate CASCADE``.

procrastinate's connections find them through ``search_path=procrastinate,public``
(:func:`service.jobs.procrastinate_conninfo`). On SQLite (jobs run in-process) this migration does nothing.

A procrastinate upgrade that changes its schema needs a new migration applying procrastinate's migration
SQL files (``procrastinate/sql/migrations/``) with the same search path.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-14
"""
from __future__ import annotations

from collections.abc import Sequence

from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

#: The PostgreSQL schema holding procrastinate's objects (also :data:`service.jobs.PROCRASTINATE_SCHEMA`).
SCHEMA = "procrastinate"


def upgrade() -> None:
    bind = op.get_bind()
    if bind.dialect.name != "postgresql":
        return
    from procrastinate.schema import SchemaManager

    sql = SchemaManager.get_schema()
    op.execute(f'CREATE SCHEMA IF NOT EXISTS "{SCHEMA}"')
    # SET LOCAL: only for this migration's transaction; the objects are created in the first schema of the
    # search path, and the function bodies resolve their names through the caller's search path.
    op.execute(f'SET LOCAL search_path TO "{SCHEMA}", public')
    # exec_driver_sql: the schema SQL holds '%' (format strings of RAISE) that must reach the server as is.
    bind.exec_driver_sql(sql.replace("%", "%%"))
    op.execute("SET LOCAL search_path TO public")


def downgrade() -> None:
    bind = op.get_bind()
    if bind.dialect.name != "postgresql":
        return
    op.execute(f'DROP SCHEMA IF EXISTS "{SCHEMA}" CASCADE')
