"""Alembic environment: migrations run on the connection (and in the transaction) that
:func:`service.store.migrate.upgrade_schema` passes in ``config.attributes``."""

from alembic import context

connection = context.config.attributes["connection"]
context.configure(connection=connection, transactional_ddl=True)
with context.begin_transaction():
    context.run_migrations()
