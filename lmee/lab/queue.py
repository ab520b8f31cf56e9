"""The campaign queue: a database of SQLite (one PC, the default) or PostgreSQL (a lab's),
through SQLAlchemy Core as the run catalogue is; the same tables on both, every change in
a transaction.

Items are campaigns: a campaign config (validated against the workflow's schema when
added; stored in the database, so the file may change later without changing the item),
``--set`` overrides, a name, a failure policy, a retry count and the rig it drives (the
rig config's name: its ``name:`` key, else its file's stem). Every time a worker runs
an item it records an *attempt* (started, ended, status, exit code, failed jobs, log,
report); the history is the attempts. Pending items are ordered by ``position``; a worker
takes the first pending item of its rigs atomically (:meth:`Queue.take`: PostgreSQL's
``SELECT … FOR UPDATE SKIP LOCKED``, SQLite's ``BEGIN IMMEDIATE``).

Where: ``--queue PATH|URL``, else ``$LMEE_QUEUE``, else ``results/queue.sqlite``; a path is
an SQLite file, ``postgresql://…`` a PostgreSQL database (psycopg 3). A queue written by an
lmee before these columns is migrated in place on first open (every row kept; an item's
rig read from its stored campaign).
"""

from __future__ import annotations

import contextlib
import dataclasses
import getpass
import json
import os
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from lmee.dbschema import create_tables, sqlite_wal
from lmee.errors import InputError, QueueUnavailable

__all__ = ["Queue", "Item", "queue_path", "queue_url", "STATUSES", "ENDED", "item_rig", "QueueUnavailable"]

STATUSES = ("pending", "running", "completed", "failed", "aborted", "interrupted")
ENDED = ("completed", "failed", "aborted", "interrupted")
POLICIES = ("stop", "continue")


def after_failure(attempt: int, retries: int, on_failure: str) -> str:
    """What an item's failed (or interrupted) ``attempt``-th attempt leads to: ``retry`` while
    retries are left, else its policy, ``stop`` (back at the front) or ``continue`` (it ends)."""
    return "retry" if attempt <= retries else on_failure
QUEUE_ENV = "LMEE_QUEUE"
#: a worker renews its registration and its running item's lease every RENEW_S seconds; an
#: attempt whose lease is older than LEASE_S (its worker killed, its PC off or cut off) ends
#: interrupted. 30 s: six renewals missed, far beyond a loaded PC's pauses (the worker's loop
#: polls every 0.2 s), and short against a run (minutes)
#: ``$LMEE_QUEUE_LEASE_S`` sets another lease (the renewal a sixth of it): the tests' 3 s
LEASE_S = float(os.environ.get("LMEE_QUEUE_LEASE_S") or 30.0)
RENEW_S = LEASE_S / 6
DEFAULT_QUEUE = "results/queue.sqlite"
#: how long one queue call retries while the database does not answer (a PostgreSQL restart, a
#: locked SQLite file): a third of the lease, so that a worker's renewal that waited it out still
#: lands inside its lease; ``$LMEE_QUEUE_RETRY_S`` sets another
RETRY_S = float(os.environ.get("LMEE_QUEUE_RETRY_S") or LEASE_S / 3)


class _CommitLost(Exception):
    """The database went away while it committed: whether the change was made is unknown
    (:func:`retried` makes the call again only where twice is once)."""

    def __init__(self, exc):
        self.exc = exc


def transient(exc: BaseException) -> bool:
    """Whether a database error is the database being away for a while (a PostgreSQL restart: a
    refused connection, a session terminated by the administrator, a connection dropped; an
    SQLite file locked), not a wrong statement or a broken file: worth trying again."""
    import sqlalchemy as sa

    if isinstance(exc, sa.exc.DBAPIError) and exc.connection_invalidated:
        return True
    if isinstance(exc, (sa.exc.OperationalError, sa.exc.InterfaceError)):
        text = str(exc.orig if getattr(exc, "orig", None) is not None else exc).lower()
        if "sqlite" in type(getattr(exc, "orig", None)).__module__:
            return "locked" in text or "busy" in text
        return True                       # psycopg's OperationalError: the server, not the statement
    return False


#: the thread's place in retried(): ``n`` (inside a retried call), ``retry`` (a call made again)
_depth = threading.local()


def retried(method=None, *, once: bool = False):
    """A queue call tried again, with a backoff from 50 ms to 2 s, while its database is away
    (:func:`transient`), for at most :data:`RETRY_S`; then :class:`QueueUnavailable`. Only the
    outermost call of a thread retries (a call made inside another is retried as part of it).

    A commit the database dropped (the server gone between the COMMIT and its answer) may have
    been made: a call is made again after it only where doing so twice is the same as once —
    an update to a state, a write that finds its own earlier one (:meth:`Queue.add` and
    :meth:`Queue.take` by a key of the call, :meth:`Queue.finish` by the state it asked for).
    ``once``: a call that is not (a token, a request row, a removal): :class:`QueueUnavailable`
    saying the change may or may not have been made."""
    import functools

    if method is None:
        return functools.partial(retried, once=once)

    @functools.wraps(method)
    def call(self, *args, **kwargs):
        if getattr(_depth, "n", 0):
            return method(self, *args, **kwargs)
        deadline = time.monotonic() + self.retry_s
        delay, told = 0.05, False
        _depth.retry = False
        while True:
            _depth.n = 1
            try:
                return method(self, *args, **kwargs)
            except Exception as exc:                  # noqa: BLE001 - sorted by transient()
                if isinstance(exc, _CommitLost):
                    if once:
                        raise QueueUnavailable(self._where(), _first_line(exc.exc), applied_unknown=True) from None
                    exc = exc.exc
                elif not transient(exc):
                    raise
                if time.monotonic() + delay > deadline:
                    raise QueueUnavailable(self._where(), _first_line(exc)) from None
                if not told:
                    import logging

                    logging.getLogger(__name__).warning("the lab's database is not answering (%s); trying again "
                                                        "for up to %.0f s", _first_line(exc), self.retry_s)
                    told = True
            finally:
                _depth.n = 0
            time.sleep(delay)
            delay = min(2 * delay, 2.0)
            _depth.retry = True

    return call


def _retrying() -> bool:
    """Whether this call of the thread is a retry (:func:`retried`): then it looks for its own
    earlier write first."""
    return bool(getattr(_depth, "retry", False))


def _call_key() -> str:
    """A key of one call (:meth:`Queue.add`, :meth:`Queue.take`), the same in its retries."""
    import uuid

    return uuid.uuid4().hex


def _first_line(exc: BaseException) -> str:
    orig = getattr(exc, "orig", None)
    text = str(orig if orig is not None else exc).strip()
    return (text.splitlines() or [type(exc).__name__])[0]


def _tables(sa):
    """The queue's tables (the same on SQLite and PostgreSQL; JSON kept as text)."""
    meta = sa.MetaData()
    T, I, F = sa.Text, sa.Integer, sa.Float
    auto = {"sqlite_autoincrement": True}             # ids never reused, as the first queues had them
    sa.Table("items", meta, sa.Column("id", I, primary_key=True, autoincrement=True),
             sa.Column("name", T, nullable=False), sa.Column("campaign", T, nullable=False),
             sa.Column("source", T, nullable=False), sa.Column("config", T, nullable=False),
             sa.Column("overrides", T, nullable=False), sa.Column("on_failure", T, nullable=False),
             sa.Column("retries", I, nullable=False), sa.Column("attempts", I, nullable=False, server_default="0"),
             sa.Column("position", F, nullable=False), sa.Column("status", T, nullable=False),
             sa.Column("submitted", F, nullable=False), sa.Column("schedule_id", I),
             sa.Column("parent_id", I), sa.Column("rig", T), sa.Column("asked_by", T),
             # the key of the call that added it: the same call made again (its commit's answer
             # lost with a restarting database) finds it rather than adding it twice
             sa.Column("add_key", T), **auto)
    sa.Table("attempts", meta, sa.Column("id", I, primary_key=True, autoincrement=True),
             sa.Column("item_id", I, sa.ForeignKey("items.id"), nullable=False),
             sa.Column("started", F, nullable=False), sa.Column("ended", F), sa.Column("status", T, nullable=False),
             sa.Column("exit_code", I), sa.Column("failed_jobs", T, nullable=False, server_default="[]"),
             sa.Column("log", T), sa.Column("report", T), sa.Column("message", T, nullable=False, server_default=""),
             sa.Column("worker_pid", I), sa.Column("workflow_pid", I), sa.Column("host", T),
             sa.Column("worker_id", I), sa.Column("lease_until", F), sa.Column("take_key", T), **auto)
    sa.Table("workers", meta, sa.Column("id", I, primary_key=True, autoincrement=True),
             sa.Column("host", T, nullable=False), sa.Column("pid", I, nullable=False),
             sa.Column("rigs", T, nullable=False), sa.Column("version", T, nullable=False),
             sa.Column("started", F, nullable=False), sa.Column("renewed", F, nullable=False),
             sa.Column("status_file", T), sa.Column("ended", F),
             # what its acquisition says (the status file's JSON), published by the worker at most
             # twice a second: read by a server on another PC; and where its live view serves
             sa.Column("run_status", T), sa.Column("live", T), **auto)
    sa.Table("adaptive_steps", meta, sa.Column("id", I, primary_key=True, autoincrement=True),
             sa.Column("item_id", I, sa.ForeignKey("items.id"), nullable=False),
             sa.Column("attempt_id", I, sa.ForeignKey("attempts.id"), nullable=False),
             sa.Column("time", F, nullable=False), sa.Column("record", T, nullable=False), sa.Column("child_id", I),
             **auto)
    # the run files each attempt recorded (its finished, failed or part files), linked by the
    # attempt's own worker as the attempt ends, however it ended (a fenced attempt's too)
    sa.Table("attempt_runs", meta, sa.Column("attempt_id", I, sa.ForeignKey("attempts.id"), primary_key=True),
             sa.Column("path", T, primary_key=True), sa.Column("state", T, nullable=False),
             sa.Column("bytes", I), sa.Column("time", F, nullable=False))
    sa.Table("control", meta, sa.Column("key", T, primary_key=True), sa.Column("value", T, nullable=False),
             sa.Column("asked_by", T), sa.Column("asked_at", F))
    sa.Table("schedules", meta, sa.Column("id", I, primary_key=True, autoincrement=True),
             sa.Column("cron", T, nullable=False), sa.Column("timezone", T, nullable=False),
             sa.Column("source", T, nullable=False), sa.Column("config", T, nullable=False),
             sa.Column("overrides", T, nullable=False), sa.Column("name", T, nullable=False),
             sa.Column("catchup", T, nullable=False), sa.Column("enabled", I, nullable=False, server_default="1"),
             sa.Column("created", F, nullable=False), sa.Column("last_fired", F), **auto)
    # one row per schedule and fire time: two workers' schedulers never queue one firing twice
    sa.Table("firings", meta, sa.Column("schedule_id", I, primary_key=True), sa.Column("fire_time", F, primary_key=True),
             sa.Column("item_id", I), sa.Column("time", F, nullable=False))
    # the lab service's tokens (lmee tokens): the SHA-256 of each, never the token
    sa.Table("tokens", meta, sa.Column("id", T, primary_key=True), sa.Column("name", T, nullable=False, unique=True),
             sa.Column("hash", T, nullable=False), sa.Column("scope", T, nullable=False), sa.Column("rigs", T),
             sa.Column("created", F, nullable=False), sa.Column("expires", F), sa.Column("last_used", F),
             sa.Column("revoked", F))
    # every change people ask for (add, remove, move, pause, resume, stop, abort): who, when, what
    sa.Table("requests", meta, sa.Column("id", I, primary_key=True, autoincrement=True),
             sa.Column("time", F, nullable=False), sa.Column("asked_by", T, nullable=False),
             sa.Column("action", T, nullable=False), sa.Column("item_id", I), sa.Column("rig", T),
             sa.Column("detail", T, nullable=False, server_default=""), **auto)
    sa.Table("notifications", meta, sa.Column("id", I, primary_key=True, autoincrement=True),
             sa.Column("time", F, nullable=False), sa.Column("item_id", I), sa.Column("channel", T, nullable=False),
             sa.Column("ok", I, nullable=False), sa.Column("detail", T, nullable=False), **auto)
    return meta


def queue_url(given: str | os.PathLike | None = None) -> str:
    """The queue's database URL: ``given``, else ``$LMEE_QUEUE``, else ``results/queue.sqlite``; a
    path (or ``sqlite:///PATH``) is an SQLite file, ``postgresql://`` (or ``postgres://``) uses
    psycopg 3 (:func:`lmee.dbschema.database_url`, as the run catalogue's)."""
    from lmee.dbschema import database_url

    return database_url(given or os.environ.get(QUEUE_ENV) or DEFAULT_QUEUE)


def item_rig(config: dict, repo=None) -> str:
    """The rig an item's campaign drives, by name: its rig config's ``name:``, else the rig
    config file's stem (``sim``, ``sim-lab``, a lab's ``lab-2.yaml`` → ``lab-2``); an archive
    reanalysis drives none (``-``)."""
    from lmee.campaign import campaign_rig_file

    if config.get("archive"):
        return "-"
    from lmee.config import load_yaml

    path = campaign_rig_file(config, repo)
    try:
        name = load_yaml(path, "rig config").get("name")
    except ValueError:                    # (ConfigError: unreadable, not YAML, not a mapping)
        name = None
    return str(name) if name else path.stem


def _who() -> str:
    """Who asks, for the queue's records: the OS user and the PC (``user@host``; the queue is
    shared by the lab's PCs)."""
    import socket

    try:
        user = getpass.getuser()
    except (OSError, KeyError):
        user = f"uid {os.getuid()}"
    return f"{user}@{socket.gethostname()}"


def queue_path(given: str | os.PathLike | None = None) -> Path:
    """Where this PC keeps the queue's local files (the worker's status file and lock beside
    it): the SQLite file itself; for a PostgreSQL queue, ``results/queue-HOST-PORT-DB`` (a name,
    not a file)."""
    url = queue_url(given)
    if url.startswith("sqlite:///"):
        return Path(url.removeprefix("sqlite:///"))
    import sqlalchemy as sa

    u = sa.engine.make_url(url)
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", f"{u.host or 'local'}-{u.port or 5432}-{u.database or ''}")
    return Path("results") / f"queue-{safe}"


@dataclass(frozen=True)
class Item:
    id: int
    name: str
    campaign: str
    source: str
    config: dict
    overrides: dict
    on_failure: str
    retries: int
    attempts: int
    position: float
    status: str
    submitted: float
    schedule_id: int | None
    parent_id: int | None = None          # the adaptive step this item is the next step of
    rig: str | None = None                # the rig its campaign drives (by name)
    asked_by: str | None = None           # who queued it

    @property
    def adaptive(self) -> bool:
        return self.config.get("adaptive") is not None

    def as_dict(self) -> dict:
        return {"id": self.id, "name": self.name, "campaign": self.campaign, "source": self.source,
                "overrides": self.overrides, "on_failure": self.on_failure, "retries": self.retries,
                "attempts": self.attempts, "status": self.status, "submitted": _iso(self.submitted),
                "schedule_id": self.schedule_id, "parent": self.parent_id, "adaptive": self.adaptive,
                "rig": self.rig, "asked_by": self.asked_by}


def _iso(t: float | None) -> str | None:
    if t is None:
        return None
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(t)) + f"{t % 1:.3f}"[1:] + time.strftime("%z",
                                                                                                   time.localtime(t))


def _end_position(c, front: bool) -> float:
    """A position before the first pending item (``front``) or after the last."""
    lo, hi = c.execute(_sql("SELECT MIN(position), MAX(position) FROM items WHERE status='pending'")).one()
    return ((lo if lo is not None else 1.0) - 1.0) if front else ((hi if hi is not None else 0.0) + 1.0)


def _sql(text: str):
    import sqlalchemy as sa
    return sa.text(text)


#: the attempts, each with its number among its item's attempts (1, 2, …) as ``n``: a derived
#: table to select from as ``a`` (one window over the table, not a count per row)
_NUMBERED_ATTEMPTS = "(SELECT *, ROW_NUMBER() OVER (PARTITION BY item_id ORDER BY id) AS n FROM attempts)"


def _owned(worker_id: int | None) -> str:
    """The condition that attempt ``:a`` is worker ``:w``'s (an attempt started without a
    worker, :meth:`Queue.start`: none's), whatever its state."""
    return "id=:a AND " + ("worker_id IS NULL" if worker_id is None else "worker_id=:w")


def _held(worker_id: int | None) -> str:
    """The fencing condition of a write about attempt ``:a``: running and held by worker ``:w``."""
    return f"{_owned(worker_id)} AND status='running'"


def _fence(attempt_id: int, worker_id: int | None) -> dict:
    """The parameters of :func:`_owned` and :func:`_held`."""
    return {"a": attempt_id, **({} if worker_id is None else {"w": worker_id})}


_HELD = _held(0)


class Queue:
    """The queue database. Methods are short transactions; safe from several processes and PCs."""

    def __init__(self, path: str | os.PathLike | None = None, clock=time.time, repo=None,
                 retry_s: float | None = None):
        import sqlalchemy as sa

        self.url = queue_url(path)
        self.retry_s = RETRY_S if retry_s is None else float(retry_s)
        # absolute: the worker's folder, locks and status file are handed to processes that run
        # elsewhere (Snakemake in its working directory); a PostgreSQL queue's is relative to here
        self.path = queue_path(path).absolute()
        self.clock, self.repo = clock, repo
        self.sqlite = self.url.startswith("sqlite:")
        if self.sqlite and not self.path.parent.is_dir():
            raise InputError(f"{self.path}: directory {self.path.parent} does not exist")
        # a connection is checked before use and made anew when its server restarted (pre-ping);
        # a PostgreSQL connection attempt gives up after 5 s (a server away is then retried by
        # retried(), within its budget) and a statement after 30 s
        self.engine = (sa.create_engine(self.url, connect_args={"timeout": 30}) if self.sqlite
                       else sa.create_engine(self.url, pool_pre_ping=True,
                                             connect_args={"connect_timeout": 5,
                                                           "options": "-c statement_timeout=30000"}))
        if self.sqlite:
            @sa.event.listens_for(self.engine, "connect")
            def _connect(dbapi, _):
                dbapi.isolation_level = None          # transactions are ours (BEGIN below)
                dbapi.execute("PRAGMA busy_timeout=30000")
                sqlite_wal(dbapi)
                dbapi.execute("PRAGMA synchronous=FULL")
                dbapi.execute("PRAGMA foreign_keys=ON")

            @sa.event.listens_for(self.engine, "begin")
            def _begin(conn):                         # one writer at a time; a read sees one state
                conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get("write") else "BEGIN")
        self.meta = _tables(sa)
        try:
            retried(lambda self: create_tables(self.engine, self.meta, lambda c: self._migrate(sa, c),
                                               begin=self.transaction))(self)
        except QueueUnavailable as exc:
            raise InputError(f"{self._where()}: cannot open the queue ({exc.why})") from None
        except sa.exc.OperationalError as exc:            # (a server not answering, a locked or unreadable file)
            raise InputError(f"{self.path if self.sqlite else self.url}: cannot open the queue "
                             f"({str(exc.orig).splitlines()[0] if exc.orig else exc})") from None
        except sa.exc.DatabaseError as exc:
            raise InputError(f"{self.path if self.sqlite else self.url}: not a queue database "
                             f"({str(exc.orig).splitlines()[0] if exc.orig else exc})") from None

    def _migrate(self, sa, c) -> None:
        """Columns a queue of an older lmee lacks, added in place; an item's rig from its campaign."""
        insp = sa.inspect(c)
        for table in self.meta.sorted_tables:
            have = {col["name"] for col in insp.get_columns(table.name)}
            for col in table.columns:
                if col.name not in have:
                    c.execute(_sql(f"ALTER TABLE {table.name} ADD COLUMN {col.name} "
                                   f"{col.type.compile(self.engine.dialect)}"))
        for row in c.execute(_sql("SELECT id, config FROM items WHERE rig IS NULL")).all():
            c.execute(_sql("UPDATE items SET rig=:r WHERE id=:i"),
                      {"r": item_rig(json.loads(row.config), self.repo), "i": row.id})

    def _where(self) -> str:
        """The database, for messages: the SQLite file, or the PostgreSQL URL without its password."""
        if self.sqlite:
            return str(self.path)
        import sqlalchemy as sa

        return sa.engine.make_url(self.url).render_as_string(hide_password=True).replace("+psycopg", "")

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> "Queue":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextlib.contextmanager
    def transaction(self) -> Iterator:
        """One transaction (SQLite: BEGIN IMMEDIATE, one writer at a time); rolled back on an
        exception. A commit the database drops raises :class:`_CommitLost` (not tried again)."""
        import sqlalchemy as sa

        with self.engine.connect().execution_options(write=True) as c:
            t = c.begin()
            try:
                yield c
            except BaseException:
                with contextlib.suppress(Exception):
                    t.rollback()
                raise
            try:
                t.commit()
            except sa.exc.DBAPIError as exc:
                if transient(exc) and not self.sqlite:
                    raise _CommitLost(exc) from exc
                raise

    def _rows(self, sql: str, **params) -> list:
        with self.engine.connect() as c:
            return c.execute(_sql(sql), params).all()

    # -- items
    def add(self, config: dict, source: str, overrides: dict | None = None, name: str | None = None,
            on_failure: str = "stop", retries: int = 0, schedule_id: int | None = None,
            front: bool = False, asked_by: str | None = None) -> int:
        """Queue a campaign (``config`` already validated, overrides applied); returns its id."""
        if on_failure not in POLICIES:
            raise InputError(f"--on-failure {on_failure!r}: choose stop or continue")
        if not (isinstance(retries, int) and retries >= 0):
            raise InputError(f"--retries {retries!r}: a whole number >= 0")
        return self._add(_call_key(), config, source, overrides, name, on_failure, retries, schedule_id, front,
                         asked_by)

    @retried
    def _add(self, key, config, source, overrides, name, on_failure, retries, schedule_id, front, asked_by) -> int:
        with self.transaction() as c:
            done = c.execute(_sql("SELECT id FROM items WHERE add_key=:k"), {"k": key}).first() \
                if _retrying() else None
            if done is not None:                 # (this call's, made before its commit's answer was lost)
                return int(done.id)
            iid = self._insert(c, config, source, overrides, name, on_failure, retries, schedule_id, front,
                               asked_by=asked_by or _who(), add_key=key)
            self._request(c, asked_by, "add", iid, item_rig(config, self.repo), name or config.get("campaign", ""))
            return iid

    def _request(self, c, asked_by, action: str, item_id=None, rig=None, detail: str = "") -> None:
        c.execute(self.meta.tables["requests"].insert().values(
            time=self.clock(), asked_by=asked_by or _who(), action=action, item_id=item_id, rig=rig,
            detail=str(detail)))

    @retried
    def requests(self, limit: int = 200) -> list[dict]:
        """The latest changes people asked for, newest first: time, who, action, item, rig, detail."""
        return [{"time": _iso(r.time), "asked_by": r.asked_by, "action": r.action, "item": r.item_id, "rig": r.rig,
                 "detail": r.detail}
                for r in self._rows("SELECT * FROM requests ORDER BY id DESC LIMIT :n", n=int(limit))]

    def _insert(self, c, config, source, overrides, name, on_failure, retries, schedule_id, front,
                parent_id=None, asked_by=None, add_key=None) -> int:
        t = self.meta.tables["items"]
        res = c.execute(t.insert().values(
            name=name or config.get("campaign", "campaign"), campaign=config.get("campaign", "?"), source=str(source),
            config=json.dumps(config), overrides=json.dumps(overrides or {}), on_failure=on_failure, retries=retries,
            position=_end_position(c, front), status="pending", submitted=self.clock(), schedule_id=schedule_id,
            parent_id=parent_id, rig=item_rig(config, self.repo), asked_by=asked_by, add_key=add_key))
        return int(res.inserted_primary_key[0])

    def _item(self, row) -> Item:
        r = row._mapping
        return Item(r["id"], r["name"], r["campaign"], r["source"], json.loads(r["config"]),
                    json.loads(r["overrides"]), r["on_failure"], r["retries"], r["attempts"],
                    r["position"], r["status"], r["submitted"], r["schedule_id"], r["parent_id"], r["rig"],
                    r["asked_by"])

    @retried
    def get(self, item_id: int) -> Item:
        rows = self._rows("SELECT * FROM items WHERE id=:i", i=item_id)
        if not rows:
            raise InputError(f"queue item {item_id}: no such item in {self.path if self.sqlite else self.url}")
        return self._item(rows[0])

    @retried
    def pending_rigs(self) -> dict[int, str]:
        """The pending items' rigs (item id → rig): what a worker without ``--rig`` chooses from."""
        return {int(r.id): r.rig for r in self._rows("SELECT id, rig FROM items WHERE status='pending'")}

    @retried
    def items(self, statuses=("running", "pending"), rigs=None) -> list[Item]:
        """Items with these statuses (of these rigs, when given): running first, then pending
        in queue order."""
        import sqlalchemy as sa

        sql = "SELECT * FROM items WHERE status IN :st" + (" AND rig IN :rigs" if rigs else "") + \
            " ORDER BY CASE WHEN status='running' THEN 0 ELSE 1 END, position, id"
        q = sa.text(sql).bindparams(sa.bindparam("st", expanding=True))
        params = {"st": list(statuses)}
        if rigs:
            q = q.bindparams(sa.bindparam("rigs", expanding=True))
            params["rigs"] = list(rigs)
        with self.engine.connect() as c:
            return [self._item(r) for r in c.execute(q, params).all()]

    @retried(once=True)
    def remove(self, item_id: int, asked_by: str | None = None) -> None:
        with self.transaction() as c:
            it = c.execute(_sql("SELECT status, rig, name FROM items WHERE id=:i"), {"i": item_id}).first()
            if it is None:
                raise InputError(f"queue item {item_id}: no such item")
            if it.status != "pending":
                raise InputError(f"queue item {item_id} is {it.status}; only a pending item can be removed "
                                 "(lmee queue abort stops a running one)")
            c.execute(_sql("DELETE FROM attempt_runs WHERE attempt_id IN (SELECT id FROM attempts WHERE item_id=:i)"),
                      {"i": item_id})
            for table in ("adaptive_steps", "attempts"):
                c.execute(_sql(f"DELETE FROM {table} WHERE item_id=:i"), {"i": item_id})
            c.execute(_sql("DELETE FROM items WHERE id=:i"), {"i": item_id})
            self._request(c, asked_by, "remove", item_id, it.rig, it.name)

    @retried
    def move(self, item_id: int, to: int, asked_by: str | None = None) -> None:
        """Put a pending item at 1-based position ``to`` among the pending items."""
        with self.transaction() as c:
            pend = [r.id for r in c.execute(_sql("SELECT id FROM items WHERE status='pending' ORDER BY position, id"))]
            if item_id not in pend:
                raise InputError(f"queue item {item_id} is not pending; only pending items can be moved")
            if not (isinstance(to, int) and to >= 1):
                raise InputError(f"--to {to!r}: a position from 1")
            pend.remove(item_id)
            pend.insert(min(to, len(pend) + 1) - 1, item_id)
            for k, iid in enumerate(pend):
                c.execute(_sql("UPDATE items SET position=:p WHERE id=:i"), {"p": float(k + 1), "i": iid})
            rig = c.execute(_sql("SELECT rig FROM items WHERE id=:i"), {"i": item_id}).scalar()
            self._request(c, asked_by, "move", item_id, rig, f"to position {to}")

    @retried
    def next_pending(self, rigs=None) -> Item | None:
        pend = [it for it in self.items(("pending",), rigs)]
        return pend[0] if pend else None

    # -- attempts
    @retried
    def start(self, item_id: int, worker_pid: int) -> int:
        """Mark the item running and open an attempt; returns the attempt id."""
        with self.transaction() as c:
            return self._start(c, item_id, worker_pid)

    def _start(self, c, item_id: int, worker_pid: int, worker_id: int | None = None, take_key=None) -> int:
        import socket

        now = self.clock()
        c.execute(_sql("UPDATE items SET status='running', attempts=attempts+1 WHERE id=:i"), {"i": item_id})
        res = c.execute(self.meta.tables["attempts"].insert().values(
            item_id=item_id, started=now, status="running", worker_pid=worker_pid, host=socket.gethostname(),
            worker_id=worker_id, lease_until=now + LEASE_S, take_key=take_key))
        return int(res.inserted_primary_key[0])

    @retried
    def paused_rigs(self) -> set[str]:
        """The rigs paused on their own (``lmee queue pause --rig NAME``)."""
        return {r.key.split(":", 1)[1] for r in self._rows("SELECT key FROM control WHERE key LIKE 'paused:%'")}

    def take(self, rigs, worker_pid: int, worker_id: int | None = None, skip=()) -> tuple[Item, int] | None:
        """The first pending item of ``rigs`` (None: of any rig), in queue order, marked running
        with a new attempt and its lease, atomically: two workers never take one item
        (PostgreSQL: ``FOR UPDATE SKIP LOCKED``; SQLite: the write lock of ``BEGIN
        IMMEDIATE``); ``skip``: rigs not to take from (paused). None when there is none."""
        return self._take(_call_key(), rigs, worker_pid, worker_id, skip)

    @retried
    def _take(self, key, rigs, worker_pid, worker_id, skip):
        import sqlalchemy as sa

        done = None
        if _retrying():                            # (this call's, made before its commit's answer was lost)
            with self.engine.connect() as c:
                done = c.execute(_sql("SELECT a.id AS attempt_id, i.* FROM attempts a JOIN items i ON "
                                      "i.id=a.item_id WHERE a.take_key=:k"), {"k": key}).first()
        if done is not None:
            item = self._item(done)
            return dataclasses.replace(item, attempts=item.attempts - 1), int(done.attempt_id)
        lock = "" if self.sqlite else " FOR UPDATE SKIP LOCKED"
        where = (" AND rig IN :rigs" if rigs is not None else "") + (" AND rig NOT IN :skip" if skip else "")
        q = sa.text(f"SELECT * FROM items WHERE status='pending'{where} ORDER BY position, id LIMIT 1" + lock)
        params: dict = {}
        if rigs is not None:
            q, params["rigs"] = q.bindparams(sa.bindparam("rigs", expanding=True)), list(rigs)
        if skip:
            q, params["skip"] = q.bindparams(sa.bindparam("skip", expanding=True)), list(skip)
        with self.transaction() as c:
            row = c.execute(q, params).first()
            if row is None:
                return None
            attempt = self._start(c, row.id, worker_pid, worker_id, take_key=key)
        return self._item(row), attempt            # as it was taken: its attempts before this one

    # -- workers and leases
    @retried(once=True)
    def register_worker(self, rigs, version: str, status_file: str | None = None, live: str | None = None) -> int:
        """A worker's row (host, pid, rigs, version, where its live view serves); renewed by
        :meth:`renew`."""
        import socket

        now = self.clock()
        with self.transaction() as c:
            res = c.execute(self.meta.tables["workers"].insert().values(
                host=socket.gethostname(), pid=os.getpid(), rigs=json.dumps(sorted(rigs) if rigs else None),
                version=version, started=now, renewed=now, status_file=status_file, live=live))
            return int(res.inserted_primary_key[0])

    @retried
    def publish_run(self, worker_id: int, run_status: str | None, attempt_id: int | None = None) -> bool:
        """What the worker's acquisition says now (its status file's JSON; None: no run), for
        ``attempt_id``: published only while that attempt is running and held by the worker
        (fenced, as every write about an attempt); returns whether it was. No run (None) is
        always published."""
        with self.transaction() as c:
            if run_status is None or attempt_id is None:
                c.execute(_sql("UPDATE workers SET run_status=:s WHERE id=:w"), {"s": run_status, "w": worker_id})
                return True
            return bool(c.execute(_sql(f"UPDATE workers SET run_status=:s WHERE id=:w AND EXISTS (SELECT 1 FROM "
                                       f"attempts WHERE {_HELD})"),
                                  {"s": run_status, "w": worker_id, "a": attempt_id}).rowcount)

    @retried
    def renew(self, worker_id: int, attempt_id: int | None = None) -> bool:
        """The worker is alive: its registration renewed, and its running attempt's lease while
        the worker still holds it — the attempt running, the worker's, its lease not yet passed
        (a lease that expired is not taken back by a late renewal, even before another worker's
        lease watch has ended the attempt). Returns whether the lease is held (True without an
        attempt)."""
        now = self.clock()
        with self.transaction() as c:
            c.execute(_sql("UPDATE workers SET renewed=:t WHERE id=:w"), {"t": now, "w": worker_id})
            if attempt_id is None:
                return True
            return bool(c.execute(_sql(f"UPDATE attempts SET lease_until=:u WHERE {_HELD} AND lease_until >= :t"),
                                  {"u": now + LEASE_S, "a": attempt_id, "w": worker_id, "t": now}).rowcount)

    @retried
    def holds(self, worker_id: int | None, attempt_id: int) -> bool:
        """Whether the attempt is running and held by the worker (what every fenced write asks)."""
        return bool(self._rows(f"SELECT 1 FROM attempts WHERE {_held(worker_id)}", **_fence(attempt_id, worker_id)))

    @retried
    def unregister_worker(self, worker_id: int) -> None:
        with self.transaction() as c:
            c.execute(_sql("UPDATE workers SET ended=:t WHERE id=:w"), {"t": self.clock(), "w": worker_id})

    @retried
    def workers(self) -> list[dict]:
        """The registered workers not ended, each ``alive`` by its last renewal (within LEASE_S)."""
        now = self.clock()
        return [{"id": r.id, "host": r.host, "pid": r.pid, "rigs": json.loads(r.rigs), "version": r.version,
                 "since": r.started, "renewed": r.renewed, "alive": now - r.renewed <= LEASE_S,
                 "status_file": r.status_file, "run_status": r.run_status, "live": r.live}
                for r in self._rows("SELECT * FROM workers WHERE ended IS NULL ORDER BY id")]

    @retried
    def expire_leases(self) -> list[dict]:
        """Every running attempt whose lease has expired (or that has none: a queue's older
        worker) ended ``interrupted`` by :meth:`interrupt`; returns them."""
        now = self.clock()
        out = []
        for a in self.running_attempts(lease_expired_at=now):
            who = f"worker {a['worker_id']} " if a["worker_id"] else "the worker "
            why = (f"{who}(host {a['host'] or '?'}, pid {a['worker_pid']}) stopped renewing its lease "
                   f"(last until {_iso(a['lease_until']) if a['lease_until'] else 'never'}): it was killed or its PC "
                   "lost power or its network")
            done = self.interrupt(a, why, lease_expired_at=now)
            if done:
                out.append(done)
        return out

    @retried
    def interrupt(self, a: dict, why: str, lease_expired_at: float | None = None) -> dict | None:
        """End the running attempt ``a`` (a row of :meth:`running_attempts`) ``interrupted`` with
        ``why``, in one transaction, and apply its item's retries and failure policy as to a
        failed attempt: a retry left or the policy ``stop`` puts it back at the front (the rig's
        worker recovers its run and takes it again), ``continue`` ends the item interrupted (the
        rig goes on with its next item). With ``lease_expired_at``, only if its lease still
        ended before then. Returns ``a`` with ``message`` and ``requeued``, or None when the
        attempt had already ended (another worker's recovery came first)."""
        n, retries = int(a["n"]), int(a["retries"])
        then_do = after_failure(n, retries, a["on_failure"])
        requeue = then_do != "continue"
        then = {"retry": f"retry {n} of {retries}: re-queued at the front", "stop": "policy stop: re-queued at the front",
                "continue": "policy continue: not re-queued"}[then_do]
        message = f"{why}; {then}"
        lease = "" if lease_expired_at is None else " AND (lease_until IS NULL OR lease_until < :t)"
        with self.transaction() as c:
            done = c.execute(_sql("UPDATE attempts SET ended=:e, status='interrupted', message=:m WHERE id=:a "
                                  f"AND status='running'{lease}"),
                             {"e": self.clock(), "m": message, "a": a["id"],
                              **({} if lease_expired_at is None else {"t": lease_expired_at})}).rowcount
            if done and requeue:
                c.execute(_sql("UPDATE items SET status='pending', position=:p WHERE id=:i"),
                          {"p": _end_position(c, True), "i": a["item_id"]})
            elif done:
                c.execute(_sql("UPDATE items SET status='interrupted' WHERE id=:i"), {"i": a["item_id"]})
        return {**a, "message": message, "requeued": requeue} if done else None

    @retried
    def link_runs(self, attempt_id: int, worker_id: int | None, runs) -> bool:
        """Link the run files an attempt recorded (``runs``: (path, state, bytes) with state
        ``completed``, ``failed`` or ``part``), or update their state. Written by the attempt's own
        worker only (``worker_id``; fenced by it, not by the attempt's status): the files are
        facts about what the attempt did, so a fenced attempt — ended ``interrupted`` when its
        lease passed — gets its run file linked too. Returns whether the attempt is the worker's."""
        with self.transaction() as c:
            own = c.execute(_sql(f"SELECT 1 FROM attempts WHERE {_owned(worker_id)}"),
                            _fence(attempt_id, worker_id)).first()
            if own is None:
                return False
            for path, state, size in runs:
                c.execute(_sql("DELETE FROM attempt_runs WHERE attempt_id=:a AND path=:p"),
                          {"a": attempt_id, "p": str(path)})
                c.execute(self.meta.tables["attempt_runs"].insert().values(
                    attempt_id=attempt_id, path=str(path), state=state, bytes=size, time=self.clock()))
            return True

    @retried
    def attempt_runs(self, attempt_id: int | None = None) -> list[dict]:
        """The run files linked to an attempt (or to every attempt), in the order linked."""
        where = "" if attempt_id is None else " WHERE attempt_id=:a"
        return [dict(r._mapping) for r in self._rows(
            "SELECT * FROM attempt_runs" + where + " ORDER BY time, path",
            **({} if attempt_id is None else {"a": attempt_id}))]

    @retried
    def set_attempt(self, attempt_id: int, worker_id: int | None = None, **fields) -> bool:
        """Fields of a running attempt (its log, its workflow's pid), written only while the
        attempt is running and held by ``worker_id`` (None: an attempt started without a
        worker, :meth:`start`); returns whether they were."""
        if not set(fields) <= {"log", "workflow_pid", "report", "message", "exit_code", "failed_jobs"}:
            raise ValueError(f"set_attempt: {sorted(fields)}")
        vals = {k: json.dumps(v) if k == "failed_jobs" else v for k, v in fields.items()}
        cols = ", ".join(f"{k}=:f_{k}" for k in vals)
        with self.transaction() as c:
            return bool(c.execute(_sql(f"UPDATE attempts SET {cols} WHERE {_held(worker_id)}"),
                                  {**{f"f_{k}": v for k, v in vals.items()}, **_fence(attempt_id, worker_id)}).rowcount)

    @retried
    def finish(self, item_id: int, attempt_id: int, status: str, exit_code: int | None = None,
               failed_jobs=(), message: str = "", report: str | None = None, requeue: str | None = None,
               worker_id: int | None = None) -> bool:
        """End an attempt with ``status``; the item becomes ``status`` too, or pending again
        (``requeue`` = "front" or "back") for a retry, a stop-policy failure or an interruption.
        Fenced: only while the attempt is running and held by ``worker_id`` (None: an attempt
        started without a worker); a late outcome — the attempt interrupted when its lease
        passed, the item running again — changes nothing. Returns whether it applied."""
        if status not in ENDED:
            raise ValueError(status)
        with self.transaction() as c:
            done = c.execute(_sql("UPDATE attempts SET ended=:e, status=:s, exit_code=:x, failed_jobs=:f, message=:m, "
                                  f"report=:r WHERE {_held(worker_id)}"),
                             {"e": self.clock(), "s": status, "x": exit_code, "f": json.dumps(list(failed_jobs)),
                              "m": message, "r": report, **_fence(attempt_id, worker_id)}).rowcount
            if not done:
                # (this call's own write, made before its commit's answer was lost: applied)
                mine = c.execute(_sql(f"SELECT status, message FROM attempts WHERE {_owned(worker_id)}"),
                                 _fence(attempt_id, worker_id)).first()
                return mine is not None and mine.status == status and mine.message == message
            if requeue:
                c.execute(_sql("UPDATE items SET status='pending', position=:p WHERE id=:i"),
                          {"p": _end_position(c, requeue == "front"), "i": item_id})
            else:
                c.execute(_sql("UPDATE items SET status=:s WHERE id=:i"), {"s": status, "i": item_id})
            return True

    @retried
    def finish_step(self, item, attempt_id: int, record: dict, message: str, report: str | None,
                    next_config: dict | None = None, next_name: str | None = None,
                    worker_id: int | None = None) -> tuple[bool, int | None]:
        """End an adaptive item's attempt completed, record its step and, when there is one, queue
        the next step at the front as its child — in one transaction: a worker killed at any
        moment leaves either the item running (recovered and re-run) or all three done, never a
        lost or a doubled step. Fenced as :meth:`finish`. Returns (whether it applied, the
        child's id)."""
        with self.transaction() as c:
            done = c.execute(_sql("UPDATE attempts SET ended=:e, status='completed', exit_code=0, failed_jobs='[]', "
                                  f"message=:m, report=:r WHERE {_held(worker_id)}"),
                             {"e": self.clock(), "m": message, "r": report,
                              **_fence(attempt_id, worker_id)}).rowcount
            if not done:
                return False, None
            c.execute(_sql("UPDATE items SET status='completed' WHERE id=:i"), {"i": item.id})
            child = None
            if next_config is not None:
                child = self._insert(c, next_config, item.source, item.overrides, next_name, item.on_failure,
                                     item.retries, None, True, parent_id=item.id, asked_by=item.asked_by)
            c.execute(self.meta.tables["adaptive_steps"].insert().values(
                item_id=item.id, attempt_id=attempt_id, time=self.clock(), record=json.dumps(record), child_id=child))
            return True, child

    @retried
    def steps(self, item_id: int | None = None) -> list[dict]:
        """The adaptive steps recorded (of one item, or all), oldest first."""
        rows = self._rows("SELECT * FROM adaptive_steps" + (" WHERE item_id=:i" if item_id is not None else "")
                          + " ORDER BY id", **({} if item_id is None else {"i": item_id}))
        return [{**json.loads(r.record), "item": r.item_id, "attempt": r.attempt_id, "time": _iso(r.time),
                 "child": r.child_id} for r in rows]

    @retried
    def running_attempts(self, lease_expired_at: float | None = None) -> list[dict]:
        """The running attempts (with their item's name and rig and their number ``n``); with
        ``lease_expired_at``, only those whose lease ended before then (or that have none)."""
        expired = "" if lease_expired_at is None else " AND (a.lease_until IS NULL OR a.lease_until < :t)"
        return [dict(r._mapping) for r in self._rows(
            f"SELECT a.*, i.name, i.rig, i.on_failure, i.retries FROM {_NUMBERED_ATTEMPTS} a JOIN items i ON "
            f"i.id=a.item_id WHERE a.status='running'{expired} ORDER BY a.id",
            **({} if lease_expired_at is None else {"t": lease_expired_at}))]

    @retried
    def history(self, item_id: int | None = None) -> list[dict]:
        """Every ended attempt (of one item, when given), oldest first (the documented
        ``history --json`` fields): ``attempt`` counts the item's attempts (1, 2, …),
        ``attempt_id`` is the attempt's row."""
        where = "" if item_id is None else " AND a.item_id=:i"
        rows = self._rows("SELECT a.*, i.name, i.campaign, i.submitted, i.parent_id, i.rig, i.asked_by, s.record, "
                          f"s.child_id FROM {_NUMBERED_ATTEMPTS} a JOIN items i ON i.id=a.item_id "
                          "LEFT JOIN adaptive_steps s ON s.attempt_id=a.id WHERE a.status != 'running'" + where
                          + " ORDER BY a.ended, a.id", **({} if item_id is None else {"i": item_id}))
        return [{"id": r.item_id, "attempt": r.n, "attempt_id": r.id, "name": r.name,
                 "campaign": r.campaign, "seconds": (r.ended - r.started) if r.ended and r.started else None,
                 "submitted": _iso(r.submitted), "started": _iso(r.started), "ended": _iso(r.ended),
                 "status": r.status, "exit_code": r.exit_code, "failed_jobs": json.loads(r.failed_jobs),
                 "log": r.log, "report": r.report, "message": r.message, "parent": r.parent_id,
                 "rig": r.rig, "host": r.host, "asked_by": r.asked_by,
                 "adaptive": ({**json.loads(r.record), "child": r.child_id} if r.record else None)}
                for r in rows]

    @retried
    def history_mark(self) -> list:
        """What changes when an attempt ends (the number of ended attempts, the last end), cheap
        to look at often."""
        n, last = self._rows("SELECT COUNT(*), MAX(ended) FROM attempts WHERE status != 'running'")[0]
        return [int(n), last]

    # -- control flags (pause, stop, abort) and settings, each with who asked and when
    @retried
    def set_flag(self, key: str, value: Any, asked_by: str | None = None) -> None:
        with self.transaction() as c:
            if value is None:
                c.execute(_sql("DELETE FROM control WHERE key=:k"), {"k": key})
            else:
                c.execute(_sql("INSERT INTO control (key, value, asked_by, asked_at) VALUES (:k, :v, :b, :t) "
                               "ON CONFLICT(key) DO UPDATE SET value=excluded.value, asked_by=excluded.asked_by, "
                               "asked_at=excluded.asked_at"),
                          {"k": key, "v": json.dumps(value), "b": asked_by or _who(), "t": self.clock()})

    @retried(once=True)
    def control(self, action: str, item: int | None = None, rigs=None, asked_by: str | None = None) -> list[str]:
        """A control request (``pause``, ``resume``, ``stop``: of ``rigs``' workers, default
        every rig; ``abort``: of running ``item``, default every running item), as rows that
        the workers act on, with who asked and when; returns the keys set."""
        key, value = {"pause": ("paused", True), "resume": ("paused", None), "stop": ("stop", True),
                      "abort": ("abort", True)}[action]
        if item is not None:
            status = self.get(item).status
            if status != "running":
                raise InputError(f"queue item {item} is {status}, not running: nothing to abort "
                                 "(lmee queue remove takes a pending one out)")
            keys = [f"{key}:{item}"]
        else:
            keys = [f"{key}:{r}" for r in rigs] if rigs else [key]
        if action == "abort" and item is None:
            # every running item, on whatever PC (none running: the next one, as before)
            keys = [f"abort:{a['item_id']}" for a in self.running_attempts()] or keys
        if action == "resume" and not rigs:
            keys += [f"paused:{r}" for r in self.paused_rigs()]          # resume: every rig
        for k in keys:
            self.set_flag(k, value, asked_by)
        with self.transaction() as c:
            for k in keys:
                target = k.partition(":")[2]
                self._request(c, asked_by, action, int(target) if target.isdigit() else None,
                              None if target.isdigit() else (target or "*"), "")
        return keys

    @retried
    def flag(self, key: str, default=None):
        rows = self._rows("SELECT value FROM control WHERE key=:k", k=key)
        return json.loads(rows[0].value) if rows else default

    @retried
    def flag_asked(self, key: str) -> dict | None:
        """Who set a flag and when (None: not set)."""
        rows = self._rows("SELECT value, asked_by, asked_at FROM control WHERE key=:k", k=key)
        return None if not rows else {"value": json.loads(rows[0].value), "asked_by": rows[0].asked_by,
                                      "asked_at": _iso(rows[0].asked_at)}

    # -- schedules
    @retried(once=True)
    def add_schedule(self, cron: str, timezone: str, config: dict, source: str, overrides: dict, name: str,
                     catchup: str) -> int:
        with self.transaction() as c:
            res = c.execute(self.meta.tables["schedules"].insert().values(
                cron=cron, timezone=timezone, source=str(source), config=json.dumps(config),
                overrides=json.dumps(overrides), name=name, catchup=catchup, created=self.clock()))
            return int(res.inserted_primary_key[0])

    @retried
    def fire(self, schedule: dict, fire_time: float, name: str, now: float) -> int | None:
        """Queue one firing of ``schedule`` (its campaign named ``name``) and move its
        ``last_fired`` to ``now``, in one transaction keyed by (schedule, fire time): a firing
        another scheduler (another worker, another PC) has queued already gives None."""
        import sqlalchemy as sa

        try:
            with self.transaction() as c:
                c.execute(self.meta.tables["firings"].insert().values(schedule_id=schedule["id"], fire_time=fire_time,
                                                                      time=now))
                cfg = {**schedule["config"], "campaign": name}
                iid = self._insert(c, cfg, schedule["source"], schedule["overrides"], name, "stop", 0, schedule["id"],
                                   False, asked_by=f"schedule {schedule['id']}")
                c.execute(_sql("UPDATE firings SET item_id=:i WHERE schedule_id=:s AND fire_time=:t"),
                          {"i": iid, "s": schedule["id"], "t": fire_time})
                c.execute(_sql("UPDATE schedules SET last_fired=:n WHERE id=:s AND (last_fired IS NULL OR "
                               "last_fired < :n)"), {"n": now, "s": schedule["id"]})
                return iid
        except sa.exc.IntegrityError:
            return None

    @retried
    def schedules(self) -> list[dict]:
        return [{"id": r.id, "cron": r.cron, "timezone": r.timezone, "source": r.source,
                 "config": json.loads(r.config), "overrides": json.loads(r.overrides), "name": r.name,
                 "catchup": r.catchup, "enabled": bool(r.enabled), "created": r.created,
                 "last_fired": r.last_fired} for r in self._rows("SELECT * FROM schedules ORDER BY id")]

    @retried
    def update_schedule(self, schedule_id: int, **fields) -> None:
        with self.transaction() as c:
            if c.execute(_sql("SELECT id FROM schedules WHERE id=:i"), {"i": schedule_id}).first() is None:
                raise InputError(f"schedule {schedule_id}: no such schedule")
            if fields.pop("delete", False):
                c.execute(_sql("DELETE FROM schedules WHERE id=:i"), {"i": schedule_id})
                return
            cols = ", ".join(f"{k}=:{k}" for k in fields)
            c.execute(_sql(f"UPDATE schedules SET {cols} WHERE id=:schedule_id"), {**fields, "schedule_id": schedule_id})

    # -- the lab service's tokens
    @retried(once=True)
    def add_token(self, name: str, scope: str, rigs=None, expires_days: float | None = None) -> str:
        """A new token named ``name`` (a revoked one's name may be taken again); returns the
        token, which is stored only as its hash."""
        from lmee.lab.tokens import check_name, check_scope, new_token, token_hash

        check_name(name)
        check_scope(scope)
        if expires_days is not None and not expires_days > 0:
            raise InputError(f"--expires {expires_days!r}: a number of days > 0")
        tid, token = new_token()
        now = self.clock()
        with self.transaction() as c:
            old = c.execute(_sql("SELECT revoked FROM tokens WHERE name=:n"), {"n": name}).first()
            if old is not None and old.revoked is None:
                raise InputError(f"token {name!r} exists (lmee tokens revoke {name} first, or choose another name)")
            c.execute(_sql("DELETE FROM tokens WHERE name=:n"), {"n": name})
            c.execute(self.meta.tables["tokens"].insert().values(
                id=tid, name=name, hash=token_hash(token), scope=scope, rigs=json.dumps(sorted(rigs)) if rigs else None,
                created=now, expires=None if expires_days is None else now + expires_days * 86400.0))
        return token

    @retried
    def tokens(self) -> list:
        from lmee.lab.tokens import Token

        return [Token(r.id, r.name, r.scope, tuple(json.loads(r.rigs)) if r.rigs else None, r.created, r.expires,
                      r.last_used, r.revoked) for r in self._rows("SELECT * FROM tokens ORDER BY created, name")]

    @retried(once=True)
    def revoke_token(self, name: str) -> None:
        with self.transaction() as c:
            n = c.execute(_sql("UPDATE tokens SET revoked=:t WHERE name=:n AND revoked IS NULL"),
                          {"t": self.clock(), "n": name}).rowcount
        if not n:
            raise InputError(f"token {name!r}: no such token (or revoked already); lmee tokens list shows them")

    @retried
    def check_token(self, token: str, touch_every_s: float = 60.0):
        """The token's row when ``token`` is a valid one (not revoked, not expired), else None;
        its last use recorded (at most once a minute)."""
        from lmee.lab.tokens import Token, same_hash, split_token

        tid = split_token(token)
        if tid is None:
            return None
        rows = self._rows("SELECT * FROM tokens WHERE id=:i", i=tid)
        now = self.clock()
        if not rows or not same_hash(rows[0].hash, token):
            return None
        r = rows[0]
        if r.revoked is not None or (r.expires is not None and now >= r.expires):
            return None
        if r.last_used is None or now - r.last_used >= touch_every_s:
            with self.transaction() as c:
                c.execute(_sql("UPDATE tokens SET last_used=:t WHERE id=:i"), {"t": now, "i": tid})
        return Token(r.id, r.name, r.scope, tuple(json.loads(r.rigs)) if r.rigs else None, r.created, r.expires,
                     now, r.revoked)

    # -- notifications
    @retried(once=True)
    def record_notification(self, item_id: int | None, channel: str, ok: bool, detail: str) -> None:
        with self.transaction() as c:
            c.execute(self.meta.tables["notifications"].insert().values(
                time=self.clock(), item_id=item_id, channel=channel, ok=int(ok), detail=detail))

    @retried
    def notifications(self) -> list[dict]:
        return [dict(r._mapping) for r in self._rows("SELECT * FROM notifications ORDER BY id")]

    @retried
    def integrity(self) -> str:
        """SQLite's ``PRAGMA integrity_check`` (``ok``); PostgreSQL keeps its own (``ok``)."""
        if not self.sqlite:
            return "ok"
        return self._rows("PRAGMA integrity_check")[0][0]
