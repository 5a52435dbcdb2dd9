"""Alembic environment: migrations run on the connection (and in the transaction) that
:func:`service.store.migrate.upgrade_schema` passes in ``config.attributes``.

Alembic runs this module itself; imported any other way (a tool walking the package), it does
nothing: ``alembic.context`` holds a configuration only while Alembic runs it.
"""

from alembic import context


def _run() -> None:
    connection = context.config.attributes["connection"]
    context.configure(connection=connection, transactional_ddl=True)
    with context.begin_transaction():
        context.run_migrations()


if getattr(context, "config", None) is not None:
    _run()
