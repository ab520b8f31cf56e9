"""Schedules: cron expressions (croniter), time-zone aware; which occurrences are due.

Pure functions of a schedule and the clock: the worker asks :func:`due` each time round its
loop with the current time and adds what it returns to the queue. Occurrences missed while
no worker ran give one catch-up item (``catchup="one"``), never a burst, or none.
"""

from __future__ import annotations

import datetime as dt
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from lmee.errors import InputError

__all__ = ["check_cron", "check_timezone", "next_occurrence", "due", "item_name"]


def check_timezone(name: str) -> ZoneInfo:
    try:
        return ZoneInfo(name)
    except (ZoneInfoNotFoundError, ValueError):
        raise InputError(f"--timezone {name!r}: not a time zone (e.g. Europe/Berlin, UTC)") from None


def check_cron(expr: str) -> str:
    from croniter import croniter

    if not croniter.is_valid(expr):
        raise InputError(f"--cron {expr!r}: not a cron expression (minute hour day month weekday, e.g. '0 2 * * *')")
    return expr


def next_occurrence(expr: str, timezone: str, after: float) -> float:
    """The first occurrence strictly after ``after`` (epoch seconds), as epoch seconds."""
    from croniter import croniter

    start = dt.datetime.fromtimestamp(after, check_timezone(timezone))
    return float(croniter(expr, start).get_next(dt.datetime).timestamp())


def due(expr: str, timezone: str, since: float, now: float, catchup: str = "one") -> list[float]:
    """Occurrences in (since, now] to add to the queue: the latest one if any fell due
    (``catchup="one"``: several missed ones still give one item), or with ``catchup="none"``
    only an occurrence within the last minute (the worker was running when it fell due)."""
    if catchup not in ("one", "none"):
        raise InputError(f"--catchup {catchup!r}: choose one or none")
    from croniter import croniter

    start = dt.datetime.fromtimestamp(since, check_timezone(timezone))
    it = croniter(expr, start)
    last = None
    while True:
        t = float(it.get_next(dt.datetime).timestamp())
        if t > now:
            break
        last = t
    if last is None:
        return []
    if catchup == "none" and now - last > 60.0:
        return []
    return [last]


def item_name(template: str, occurrence: float, timezone: str) -> str:
    """The item's (and campaign's) name for one occurrence: ``nightly-{date:%Y%m%d}``."""
    when = dt.datetime.fromtimestamp(occurrence, check_timezone(timezone))
    try:
        return template.format(date=when)
    except (KeyError, IndexError, ValueError) as exc:
        raise InputError(f"--name {template!r}: {exc}; use {{date:%Y%m%d}} for the occurrence's date") from None
