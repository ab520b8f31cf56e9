"""Tables made once, whoever else opens the same new database at that moment.

The queue and the run catalogue create their tables (and add the columns an older lmee's
lack) as they open a database. On a lab's PostgreSQL, several processes open a new one at
once — two workers started together, items added from several PCs — and PostgreSQL's
``CREATE TABLE`` is not safe to race: the loser fails on a catalog constraint
(``pg_type_typname_nsp_index``), not with "already exists". :func:`create_tables` makes the
tables in one transaction under a PostgreSQL advisory lock (transaction-scoped, released at
its end), so the others wait and then find the tables. On SQLite the file's own write lock
serialises writers; a create that loses the race there says "already exists", and is tried
once more (then it finds the table). :func:`sqlite_wal` puts a new SQLite connection in WAL
mode, tried again while another connection holds the file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

__all__ = ["create_tables", "database_url", "sqlite_wal", "SCHEMA_LOCK"]

#: the advisory lock key of lmee's table creation on PostgreSQL ("LMEE" in ASCII)
SCHEMA_LOCK = 0x4C4D4545


def database_url(url: str | os.PathLike) -> str:
    """A database as SQLAlchemy opens it: a plain path is an SQLite file; a ``postgresql://``
    (or ``postgres://``) URL as every PostgreSQL user writes it uses psycopg 3, the installed
    driver (SQLAlchemy's default for it is psycopg2); any other URL as it is. The run
    catalogue's and the lab queue's."""
    url = str(url)
    if "://" not in url:
        return f"sqlite:///{Path(url).resolve()}"
    scheme, rest = url.split("://", 1)
    return f"postgresql+psycopg://{rest}" if scheme in ("postgresql", "postgres") else url


def create_tables(engine, meta, migrate: Callable | None = None, begin: Callable | None = None) -> None:
    """``meta``'s tables created where missing and ``migrate(connection)`` run, in one
    transaction (``begin()``: a context manager giving one; default ``engine.begin()``),
    serialised with every other lmee process doing the same on the database."""
    import sqlalchemy as sa

    for attempt in (1, 2):
        try:
            with (begin() if begin is not None else engine.begin()) as c:
                if c.dialect.name == "postgresql":
                    c.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": SCHEMA_LOCK})
                meta.create_all(c)
                if migrate is not None:
                    migrate(c)
            return
        except sa.exc.OperationalError as exc:
            if attempt == 2 or "already exists" not in str(exc.orig or exc):
                raise


def sqlite_wal(dbapi_conn, wait_s: float = 30.0) -> None:
    """``PRAGMA journal_mode=WAL`` on a new SQLite connection (the DB-API one), tried again for
    up to ``wait_s`` while another connection holds the file: turning a new database to WAL
    needs it alone, and SQLite answers "database is locked" at once there, whatever its busy
    timeout (seen with six openers of a new catalogue at once)."""
    import sqlite3
    import time

    deadline = time.monotonic() + wait_s
    while True:
        try:
            dbapi_conn.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.02)
