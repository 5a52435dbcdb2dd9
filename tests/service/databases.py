"""Databases for the store tests: SQLite under ``tmp_path`` or a fresh PostgreSQL database.

PostgreSQL is the server the project's machines run (``SELFSUP3D_TEST_POSTGRES_URL``,
default ``postgresql://postgres@127.0.0.1:5432/postgres``); each test gets its own database,
created on entry and dropped (``WITH (FORCE)``) on exit. Unreachable: the test skips with a
one-line reason, or fails when ``CI=true`` (CI must never silently skip an engine).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import psycopg
import pytest
from sqlalchemy.engine import make_url

ADMIN_URL = os.environ.get(
    "SELFSUP3D_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/postgres"
)
ENGINES = ["sqlite", "postgresql"]


def _admin() -> psycopg.Connection:
    try:
        return psycopg.connect(ADMIN_URL, autocommit=True, connect_timeout=5)
    except psycopg.OperationalError as exc:
        where = make_url(ADMIN_URL).render_as_string(hide_password=True)
        reason = f"PostgreSQL unreachable at {where}: {str(exc).strip().splitlines()[0]}"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"{reason} (CI=true: the PostgreSQL tests must run)", pytrace=False)
        pytest.skip(reason)


@contextmanager
def postgres_database() -> Iterator[str]:
    """A fresh database; yields its ``postgresql://`` URL, drops it afterwards."""
    name = f"selfsup3d_test_{uuid.uuid4().hex[:12]}"
    with _admin() as admin:
        admin.execute(f'CREATE DATABASE "{name}"')
    try:
        yield make_url(ADMIN_URL).set(database=name).render_as_string(hide_password=False)
    finally:
        with _admin() as admin:
            admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@contextmanager
def database(engine: str) -> Iterator[str | None]:
    """``None`` (the default SQLite file) or the URL of a fresh PostgreSQL database."""
    if engine == "sqlite":
        yield None
    else:
        with postgres_database() as url:
            yield url
