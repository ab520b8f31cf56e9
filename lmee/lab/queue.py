"""The campaign queue: one SQLite database (WAL, every change in a transaction).

Items are campaigns: a campaign config (validated against the workflow's schema when
added; stored in the database, so the file may change later without changing the item),
``--set`` overrides, a name, a failure policy and a retry count. Every time the worker runs
an item it records an *attempt* (started, ended, status, exit code, failed jobs, log,
report); the history is the attempts. Pending items are ordered by ``position``.

Default location: ``--queue PATH``, else ``$LMEE_QUEUE``, else ``results/queue.sqlite``.
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from lmee.errors import InputError

__all__ = ["Queue", "Item", "queue_path", "STATUSES", "ENDED"]

STATUSES = ("pending", "running", "completed", "failed", "aborted", "interrupted")
ENDED = ("completed", "failed", "aborted", "interrupted")
POLICIES = ("stop", "continue")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS items (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    campaign TEXT NOT NULL,
    source TEXT NOT NULL,
    config TEXT NOT NULL,
    overrides TEXT NOT NULL,
    on_failure TEXT NOT NULL,
    retries INTEGER NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    position REAL NOT NULL,
    status TEXT NOT NULL,
    submitted REAL NOT NULL,
    schedule_id INTEGER
);
CREATE TABLE IF NOT EXISTS attempts (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    item_id INTEGER NOT NULL REFERENCES items(id),
    started REAL NOT NULL,
    ended REAL,
    status TEXT NOT NULL,
    exit_code INTEGER,
    failed_jobs TEXT NOT NULL DEFAULT '[]',
    log TEXT,
    report TEXT,
    message TEXT NOT NULL DEFAULT '',
    worker_pid INTEGER,
    workflow_pid INTEGER
);
CREATE TABLE IF NOT EXISTS adaptive_steps (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    item_id INTEGER NOT NULL REFERENCES items(id),
    attempt_id INTEGER NOT NULL REFERENCES attempts(id),
    time REAL NOT NULL,
    record TEXT NOT NULL,
    child_id INTEGER
);
CREATE TABLE IF NOT EXISTS control (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS schedules (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    cron TEXT NOT NULL,
    timezone TEXT NOT NULL,
    source TEXT NOT NULL,
    config TEXT NOT NULL,
    overrides TEXT NOT NULL,
    name TEXT NOT NULL,
    catchup TEXT NOT NULL,
    enabled INTEGER NOT NULL DEFAULT 1,
    created REAL NOT NULL,
    last_fired REAL
);
CREATE TABLE IF NOT EXISTS notifications (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time REAL NOT NULL,
    item_id INTEGER,
    channel TEXT NOT NULL,
    ok INTEGER NOT NULL,
    detail TEXT NOT NULL
);
"""


def queue_path(given: str | os.PathLike | None = None) -> Path:
    """``given``, else ``$LMEE_QUEUE``, else ``results/queue.sqlite``."""
    return Path(given or os.environ.get("LMEE_QUEUE") or "results/queue.sqlite")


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

    @property
    def adaptive(self) -> bool:
        return self.config.get("adaptive") is not None

    def as_dict(self) -> dict:
        return {"id": self.id, "name": self.name, "campaign": self.campaign, "source": self.source,
                "overrides": self.overrides, "on_failure": self.on_failure, "retries": self.retries,
                "attempts": self.attempts, "status": self.status, "submitted": _iso(self.submitted),
                "schedule_id": self.schedule_id, "parent": self.parent_id, "adaptive": self.adaptive}


def _iso(t: float | None) -> str | None:
    if t is None:
        return None
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(t)) + f"{t % 1:.3f}"[1:] + time.strftime("%z",
                                                                                                   time.localtime(t))


def _end_position(c: sqlite3.Connection, front: bool) -> float:
    """A position before the first pending item (``front``) or after the last."""
    lo, hi = c.execute("SELECT MIN(position), MAX(position) FROM items WHERE status='pending'").fetchone()
    return ((lo if lo is not None else 1.0) - 1.0) if front else ((hi if hi is not None else 0.0) + 1.0)


#: an attempt's number among its item's attempts (1, 2, …), as SQL over the row ``a``
_ATTEMPT_NUMBER = "(SELECT COUNT(*) FROM attempts b WHERE b.item_id=a.item_id AND b.id<=a.id)"


class Queue:
    """The queue database. Methods are short transactions; safe from several processes."""

    def __init__(self, path: str | os.PathLike | None = None, clock=time.time):
        self.path = queue_path(path)
        if not self.path.parent.is_dir():
            raise InputError(f"{self.path}: directory {self.path.parent} does not exist")
        self.clock = clock
        try:
            self._db = sqlite3.connect(self.path, timeout=30, isolation_level=None)
            self._db.row_factory = sqlite3.Row
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._db.executescript(_SCHEMA)
            cols = {r["name"] for r in self._db.execute("PRAGMA table_info(items)")}
            if "parent_id" not in cols:                 # a queue of an lmee before adaptive campaigns
                self._db.execute("ALTER TABLE items ADD COLUMN parent_id INTEGER")
        except sqlite3.DatabaseError as exc:
            raise InputError(f"{self.path}: not a queue database ({exc})") from None

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> "Queue":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextlib.contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """BEGIN IMMEDIATE … COMMIT (ROLLBACK on an exception): one writer at a time."""
        self._db.execute("BEGIN IMMEDIATE")
        try:
            yield self._db
        except BaseException:
            self._db.execute("ROLLBACK")
            raise
        self._db.execute("COMMIT")

    # -- items
    def add(self, config: dict, source: str, overrides: dict | None = None, name: str | None = None,
            on_failure: str = "stop", retries: int = 0, schedule_id: int | None = None,
            front: bool = False) -> int:
        """Queue a campaign (``config`` already validated, overrides applied); returns its id."""
        if on_failure not in POLICIES:
            raise InputError(f"--on-failure {on_failure!r}: choose stop or continue")
        if not (isinstance(retries, int) and retries >= 0):
            raise InputError(f"--retries {retries!r}: a whole number >= 0")
        with self.transaction() as c:
            return self._insert(c, config, source, overrides, name, on_failure, retries, schedule_id, front)

    def _insert(self, c, config, source, overrides, name, on_failure, retries, schedule_id, front,
                parent_id=None) -> int:
        pos = _end_position(c, front)
        cur = c.execute(
            "INSERT INTO items (name, campaign, source, config, overrides, on_failure, retries, position, status, "
            "submitted, schedule_id, parent_id) VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'pending', ?, ?, ?)",
            (name or config.get("campaign", "campaign"), config.get("campaign", "?"), str(source),
             json.dumps(config), json.dumps(overrides or {}), on_failure, retries, pos, self.clock(),
             schedule_id, parent_id))
        return int(cur.lastrowid)

    def _item(self, row) -> Item:
        return Item(row["id"], row["name"], row["campaign"], row["source"], json.loads(row["config"]),
                    json.loads(row["overrides"]), row["on_failure"], row["retries"], row["attempts"],
                    row["position"], row["status"], row["submitted"], row["schedule_id"], row["parent_id"])

    def get(self, item_id: int) -> Item:
        row = self._db.execute("SELECT * FROM items WHERE id=?", (item_id,)).fetchone()
        if row is None:
            raise InputError(f"queue item {item_id}: no such item in {self.path}")
        return self._item(row)

    def items(self, statuses=("running", "pending")) -> list[Item]:
        """Items with these statuses: running first, then pending in queue order."""
        marks = ",".join("?" * len(statuses))
        rows = self._db.execute(f"SELECT * FROM items WHERE status IN ({marks}) "
                                "ORDER BY status != 'running', position, id", tuple(statuses)).fetchall()
        return [self._item(r) for r in rows]

    def remove(self, item_id: int) -> None:
        with self.transaction() as c:
            it = c.execute("SELECT status FROM items WHERE id=?", (item_id,)).fetchone()
            if it is None:
                raise InputError(f"queue item {item_id}: no such item")
            if it["status"] != "pending":
                raise InputError(f"queue item {item_id} is {it['status']}; only a pending item can be removed "
                                 "(lmee queue abort stops a running one)")
            c.execute("DELETE FROM adaptive_steps WHERE item_id=?", (item_id,))
            c.execute("DELETE FROM attempts WHERE item_id=?", (item_id,))
            c.execute("DELETE FROM items WHERE id=?", (item_id,))

    def move(self, item_id: int, to: int) -> None:
        """Put a pending item at 1-based position ``to`` among the pending items."""
        with self.transaction() as c:
            pend = [r["id"] for r in c.execute("SELECT id FROM items WHERE status='pending' ORDER BY position, id")]
            if item_id not in pend:
                raise InputError(f"queue item {item_id} is not pending; only pending items can be moved")
            if not (isinstance(to, int) and to >= 1):
                raise InputError(f"--to {to!r}: a position from 1")
            pend.remove(item_id)
            pend.insert(min(to, len(pend) + 1) - 1, item_id)
            for i, iid in enumerate(pend):
                c.execute("UPDATE items SET position=? WHERE id=?", (float(i + 1), iid))

    def next_pending(self) -> Item | None:
        row = self._db.execute("SELECT * FROM items WHERE status='pending' ORDER BY position, id LIMIT 1").fetchone()
        return self._item(row) if row else None

    # -- attempts
    def start(self, item_id: int, worker_pid: int) -> int:
        """Mark the item running and open an attempt; returns the attempt id."""
        with self.transaction() as c:
            c.execute("UPDATE items SET status='running', attempts=attempts+1 WHERE id=?", (item_id,))
            cur = c.execute("INSERT INTO attempts (item_id, started, status, worker_pid) VALUES (?, ?, 'running', ?)",
                            (item_id, self.clock(), worker_pid))
            return int(cur.lastrowid)

    def set_attempt(self, attempt_id: int, **fields) -> None:
        cols = ", ".join(f"{k}=?" for k in fields)
        vals = [json.dumps(v) if k == "failed_jobs" else v for k, v in fields.items()]
        with self.transaction() as c:
            c.execute(f"UPDATE attempts SET {cols} WHERE id=?", (*vals, attempt_id))

    def finish(self, item_id: int, attempt_id: int, status: str, exit_code: int | None = None,
               failed_jobs=(), message: str = "", report: str | None = None, requeue: str | None = None) -> None:
        """End an attempt with ``status``; the item becomes ``status`` too, or pending again
        (``requeue`` = "front" or "back") for a retry, a stop-policy failure or an interruption."""
        if status not in ENDED:
            raise ValueError(status)
        with self.transaction() as c:
            c.execute("UPDATE attempts SET ended=?, status=?, exit_code=?, failed_jobs=?, message=?, report=? "
                      "WHERE id=?", (self.clock(), status, exit_code, json.dumps(list(failed_jobs)), message, report,
                                     attempt_id))
            if requeue:
                c.execute("UPDATE items SET status='pending', position=? WHERE id=?",
                          (_end_position(c, requeue == "front"), item_id))
            else:
                c.execute("UPDATE items SET status=? WHERE id=?", (status, item_id))

    def finish_step(self, item, attempt_id: int, record: dict, message: str, report: str | None,
                    next_config: dict | None = None, next_name: str | None = None) -> int | None:
        """End an adaptive item's attempt completed, record its step and, when there is one, queue
        the next step at the front as its child — in one transaction: a worker killed at any
        moment leaves either the item running (recovered and re-run) or all three done, never a
        lost or a doubled step. Returns the child's id."""
        with self.transaction() as c:
            c.execute("UPDATE attempts SET ended=?, status='completed', exit_code=0, failed_jobs='[]', message=?, "
                      "report=? WHERE id=?", (self.clock(), message, report, attempt_id))
            c.execute("UPDATE items SET status='completed' WHERE id=?", (item.id,))
            child = None
            if next_config is not None:
                child = self._insert(c, next_config, item.source, item.overrides, next_name, item.on_failure,
                                     item.retries, None, True, parent_id=item.id)
            c.execute("INSERT INTO adaptive_steps (item_id, attempt_id, time, record, child_id) VALUES (?, ?, ?, ?, ?)",
                      (item.id, attempt_id, self.clock(), json.dumps(record), child))
            return child

    def steps(self, item_id: int | None = None) -> list[dict]:
        """The adaptive steps recorded (of one item, or all), oldest first."""
        rows = self._db.execute("SELECT * FROM adaptive_steps" + (" WHERE item_id=?" if item_id is not None else "")
                                + " ORDER BY id", (() if item_id is None else (item_id,))).fetchall()
        return [{**json.loads(r["record"]), "item": r["item_id"], "attempt": r["attempt_id"], "time": _iso(r["time"]),
                 "child": r["child_id"]} for r in rows]

    def running_attempts(self) -> list[sqlite3.Row]:
        return self._db.execute(f"SELECT a.*, i.name, {_ATTEMPT_NUMBER} AS n FROM attempts a JOIN items i ON "
                                "i.id=a.item_id WHERE a.status='running' ORDER BY a.id").fetchall()

    def history(self, item_id: int | None = None) -> list[dict]:
        """Every ended attempt (of one item, when given), oldest first (the documented
        ``history --json`` fields): ``attempt`` counts the item's attempts (1, 2, …),
        ``attempt_id`` is the attempt's row."""
        where = "" if item_id is None else " AND a.item_id=?"
        rows = self._db.execute("SELECT a.*, i.name, i.campaign, i.submitted, i.parent_id, s.record, s.child_id, "
                                f"{_ATTEMPT_NUMBER} AS n FROM attempts a JOIN items i ON i.id=a.item_id LEFT JOIN adaptive_steps s ON "
                                "s.attempt_id=a.id WHERE a.status != 'running'" + where + " ORDER BY a.ended, a.id",
                                () if item_id is None else (item_id,)).fetchall()
        return [{"id": r["item_id"], "attempt": r["n"], "attempt_id": r["id"], "name": r["name"],
                 "campaign": r["campaign"], "seconds": (r["ended"] - r["started"]) if r["ended"] and r["started"]
                 else None,
                 "submitted": _iso(r["submitted"]), "started": _iso(r["started"]), "ended": _iso(r["ended"]),
                 "status": r["status"], "exit_code": r["exit_code"], "failed_jobs": json.loads(r["failed_jobs"]),
                 "log": r["log"], "report": r["report"], "message": r["message"], "parent": r["parent_id"],
                 "adaptive": ({**json.loads(r["record"]), "child": r["child_id"]} if r["record"] else None)}
                for r in rows]

    # -- control flags (pause, stop, abort) and settings
    def set_flag(self, key: str, value: Any) -> None:
        with self.transaction() as c:
            if value is None:
                c.execute("DELETE FROM control WHERE key=?", (key,))
            else:
                c.execute("INSERT INTO control (key, value) VALUES (?, ?) ON CONFLICT(key) DO UPDATE SET value="
                          "excluded.value", (key, json.dumps(value)))

    def flag(self, key: str, default=None):
        row = self._db.execute("SELECT value FROM control WHERE key=?", (key,)).fetchone()
        return json.loads(row["value"]) if row else default

    # -- schedules
    def add_schedule(self, cron: str, timezone: str, config: dict, source: str, overrides: dict, name: str,
                     catchup: str) -> int:
        with self.transaction() as c:
            cur = c.execute("INSERT INTO schedules (cron, timezone, source, config, overrides, name, catchup, created) "
                            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)", (cron, timezone, str(source), json.dumps(config),
                                                               json.dumps(overrides), name, catchup, self.clock()))
            return int(cur.lastrowid)

    def schedules(self) -> list[dict]:
        rows = self._db.execute("SELECT * FROM schedules ORDER BY id").fetchall()
        return [{"id": r["id"], "cron": r["cron"], "timezone": r["timezone"], "source": r["source"],
                 "config": json.loads(r["config"]), "overrides": json.loads(r["overrides"]), "name": r["name"],
                 "catchup": r["catchup"], "enabled": bool(r["enabled"]), "created": r["created"],
                 "last_fired": r["last_fired"]} for r in rows]

    def update_schedule(self, schedule_id: int, **fields) -> None:
        with self.transaction() as c:
            if c.execute("SELECT id FROM schedules WHERE id=?", (schedule_id,)).fetchone() is None:
                raise InputError(f"schedule {schedule_id}: no such schedule")
            if fields.pop("delete", False):
                c.execute("DELETE FROM schedules WHERE id=?", (schedule_id,))
                return
            cols = ", ".join(f"{k}=?" for k in fields)
            c.execute(f"UPDATE schedules SET {cols} WHERE id=?", (*fields.values(), schedule_id))

    # -- notifications
    def record_notification(self, item_id: int | None, channel: str, ok: bool, detail: str) -> None:
        with self.transaction() as c:
            c.execute("INSERT INTO notifications (time, item_id, channel, ok, detail) VALUES (?, ?, ?, ?, ?)",
                      (self.clock(), item_id, channel, int(ok), detail))

    def notifications(self) -> list[dict]:
        return [dict(r) for r in self._db.execute("SELECT * FROM notifications ORDER BY id").fetchall()]

    def integrity(self) -> str:
        return self._db.execute("PRAGMA integrity_check").fetchone()[0]
