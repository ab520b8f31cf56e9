"""The run catalogue: find archived runs by what they are (`lmee runs`).

One row per run file, read from the file's MCAP summary and metadata records (and its
``/rig/event`` messages through the chunks' indexes: faults and suspensions), never a full
scan of a finished file; a file without a summary (a crash, an unfinished part) is read by
the linear scan ``lmee recover`` uses. Rows live in a database named by URL (SQLAlchemy
Core): ``sqlite:///results/catalog.sqlite`` by default — WAL, one transaction per file, so
a crash mid-index loses no row already written. Re-indexing skips a file whose size and
mtime are unchanged and marks a vanished one ``missing`` (its row is kept).

Pure parts (:func:`run_row`, :func:`parse_filter`) and the database (:class:`Catalog`) are
apart; the CLI (``lmee runs``) is at the edge.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from lmee.dbschema import create_tables, database_url, sqlite_wal  # noqa: F401  (database_url: lmee.catalog's too)
from lmee.errors import InputError
from lmee.protocol import run_rotation_deg

__all__ = ["COLUMNS", "CATALOG_ENV", "DEFAULT_CATALOG", "run_row", "parse_filter", "Filter", "Catalog",
           "catalog_url", "run_files"]

#: the environment variable naming the catalogue (a URL or an SQLite file's path)
CATALOG_ENV = "LMEE_CATALOG"
DEFAULT_CATALOG = "results/catalog.sqlite"

#: column → (type, what it is); ``hand.<parameter>`` filters look into ``hand``
COLUMNS: dict[str, tuple[str, str]] = {
    "path": ("text", "the run file's absolute path"),
    "size": ("int", "bytes"),
    "mtime_ns": ("int", "modification time, ns since the epoch"),
    "state": ("text", "complete, failed, crashed, partial, corrupt (a chunk fails its CRC), unreadable or missing"),
    "reason": ("text", "why unreadable or corrupt, or what a partial file lacks"),
    "format_version": ("int", "lmee-run format version"),
    "run_id": ("text", "the run's id"),
    "campaign": ("text", "the campaign that recorded it (its record, else the results folder)"),
    "plan": ("text", "protocol or homing"),
    "grasp_angle_deg": ("float", "Operation 1's joint angle"),
    "rotation_deg": ("float", "Operation 2's rotation (the paper's 20; a run recorded before it was kept: 20)"),
    "protocol_step_deg": ("float", "basic motion"),
    "frame_every_steps": ("int", "a camera frame every n basic motions"),
    "rig": ("text", "the rig's name (its config file's stem, or the campaign's rig)"),
    "rig_kind": ("text", "sim or lab"),
    "can_interface": ("text", "python-can interface"),
    "can_channel": ("text", "CAN channel"),
    "camera": ("text", "camera backend:device:resolution"),
    "hand": ("json", "the hand and object parameters"),
    "hand_hash": ("text", "sha256 of the parameters (12 hex)"),
    "calibration_method": ("text", "checkerboard, marker or file"),
    "calibration_rms_px": ("float", "the calibration's RMS reprojection error"),
    "lmee_version": ("text", "lmee that recorded it"),
    "lmee_code": ("text", "code fingerprint (workflow runs)"),
    "config_hash": ("text", "the campaign config's hash (workflow runs)"),
    "start_utc": ("text", "the run's start, ISO 8601 UTC"),
    "start_ns": ("int", "the run's start, ns since the epoch"),
    "end_utc": ("text", "its last message, ISO 8601 UTC"),
    "duration_s": ("float", "from its first to its last message"),
    "frames": ("int", "camera frames"),
    "counts": ("json", "messages per topic"),
    "faults": ("int", "fault and run_failed events"),
    "fault_reasons": ("json", "their messages"),
    "suspensions": ("int", "times the hand was held"),
    "suspension_reasons": ("json", "why"),
    "queue_item": ("text", "the queue item that recorded it, when known"),
    "indexed_utc": ("text", "when this row was written"),
}


def catalog_url(given: str | None = None) -> str:
    """``--catalog``, else ``$LMEE_CATALOG``, else ``results/catalog.sqlite`` (:func:`database_url`)."""
    return database_url(given or os.environ.get(CATALOG_ENV) or DEFAULT_CATALOG)


def run_files(paths: Iterable[str]) -> list[Path]:
    """Files, folders (recursively) and globs → the ``.mcap`` files named (sorted, unique).
    A path that names nothing is an InputError naming it."""
    import glob

    out: set[Path] = set()
    for p in paths:
        hits = [Path(h) for h in glob.glob(p, recursive=True)] if any(c in p for c in "*?[") else [Path(p)]
        if not hits or not any(h.exists() for h in hits):
            raise InputError(f"{p}: no such file or folder")
        for h in hits:
            if h.is_dir():
                out.update(q.resolve() for q in h.rglob("*.mcap") if q.is_file())
            elif h.is_file():
                out.add(h.resolve())
    return sorted(out)


def _state_of_name(name: str) -> str | None:
    if name.endswith(".failed.mcap") or re.search(r"\.failed-\d+\.mcap$", name):
        return "failed"
    if re.search(r"\.crashed(-\d+)?\.mcap$", name):
        return "crashed"
    if name.endswith(".part.mcap"):
        return "partial"
    return None


def _utc(ns: int | None) -> str | None:
    if ns is None:
        return None
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ns / 1e9)) + f".{int(ns % 1_000_000_000) // 1_000_000:03d}Z"


def run_row(path, verify: bool = True) -> dict[str, Any]:
    """The catalogue's row of one run file (:data:`COLUMNS`); an unreadable file is a row with
    ``state = unreadable`` and the reason, never an exception. ``verify``: every chunk's CRC
    checked too (:meth:`lmee.runfile.RunReader.verify`, ~3 s/GB): a damaged one makes the row
    ``corrupt`` with the reason, so ``complete`` means intact."""
    from lmee.runfile import RunFileError, RunReader
    from lmee.runfile.schema import _READ_ERRORS, _describe

    p = Path(path).resolve()
    st = p.stat()
    row: dict[str, Any] = {k: None for k in COLUMNS}
    row.update(path=str(p), size=st.st_size, mtime_ns=st.st_mtime_ns, indexed_utc=_utc(time.time_ns()))
    try:
        reader = RunReader(p)
        table = reader.chunk_table()
        if table is None:                         # no summary: one linear scan (as lmee recover)
            counts, events = {}, []
            for topic, _, raw, _, _ in reader.walk():
                counts[topic] = counts.get(topic, 0) + 1
                if topic == "/rig/event":
                    events.append(json.loads(raw))
            start = end = None
        else:
            counts = reader.expected_counts() or {}
            events, start, end = _events_and_span(p)
    except RunFileError as exc:
        return {**row, "state": "unreadable", "reason": str(exc).removeprefix(f"{p}: ")}
    except _READ_ERRORS as exc:                   # a damaged chunk met while reading its events
        return {**row, "state": "corrupt", "reason": f"a chunk cannot be read ({_describe(exc)})"}
    except OSError as exc:                        # no permission, an I/O error: a row that says so
        return {**row, "state": "unreadable", "reason": f"{type(exc).__name__}: {exc.strerror or exc}"}
    md = reader.metadata
    run, rig, hand = md.get("run", {}), md.get("rig", {}), md.get("hand", {})
    cal, camp = md.get("calibration", {}), md.get("campaign", {})
    state = _state_of_name(p.name) or ("complete" if table is not None else "partial")
    reason = None if table is not None else (reader.problem or "no summary (unfinished)")
    params = hand.get("parameters") or None
    cam = rig.get("camera") or {}
    kind = run.get("plan", "protocol")
    config_file = rig.get("config_file")
    row.update(
        state=state, reason=reason, format_version=run.get("format_version"), run_id=run.get("run_id"),
        campaign=camp.get("campaign") or (p.parent.parent.name if p.parent.name == "runs" else None),
        plan=kind, grasp_angle_deg=run.get("grasp_angle_deg"),
        rotation_deg=run_rotation_deg(run) if kind == "protocol" else None,
        protocol_step_deg=run.get("protocol_step_deg"), frame_every_steps=cam.get("frame_every_steps"),
        rig=camp.get("rig") or (Path(config_file).stem if config_file else rig.get("kind")),
        rig_kind=rig.get("kind") or run.get("rig_kind"), can_interface=(rig.get("can") or {}).get("interface"),
        can_channel=(rig.get("can") or {}).get("channel"),
        camera=f"{cam.get('backend')}:{cam.get('device', '')}:{cam.get('width_px')}x{cam.get('height_px')}"
        if cam else None,
        hand=params, hand_hash=hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:12]
        if params else None,
        calibration_method=cal.get("method"), calibration_rms_px=cal.get("rms_px"),
        lmee_version=run.get("lmee_version"), lmee_code=camp.get("lmee_code"), config_hash=camp.get("config_hash"),
        start_ns=run.get("start_ns"), start_utc=_utc(run.get("start_ns")), end_utc=_utc(end),
        duration_s=(end - start) / 1e9 if start is not None and end is not None else None,
        frames=counts.get("/camera/image", 0), counts=counts, queue_item=run.get("queue_item"))
    faults = [e.get("message", "") for e in events if e.get("kind") in ("fault", "run_failed")]
    held = [e.get("message", "") for e in events if e.get("kind") == "suspended"]
    row.update(faults=len(faults), fault_reasons=faults, suspensions=len(held), suspension_reasons=held)
    if verify and table is not None:
        damage = reader.verify(table)
        if damage:
            row.update(state="corrupt", reason=damage)
    return row


def verified_state(path) -> tuple[str, str | None] | None:
    """(``corrupt``, why) when a finished run file fails its chunks' CRCs, else None."""
    from lmee.runfile import RunFileError, RunReader

    try:
        damage = RunReader(path).verify()
    except RunFileError as exc:
        return "unreadable", str(exc).removeprefix(f"{Path(path).resolve()}: ").removeprefix(f"{path}: ")
    return ("corrupt", damage) if damage else None


def _events_and_span(path: Path):
    """A finished file's /rig/event messages (only the chunks that hold them are read) and
    the time span of its messages (the summary's statistics)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f)
        stats = r.get_summary().statistics
        events = [json.loads(m.data) for _, _, m in r.iter_messages(topics=["/rig/event"], log_time_order=False)]
    start = stats.message_start_time if stats else None
    end = stats.message_end_time if stats else None
    return events, start, end


# ---- filters ---------------------------------------------------------------------------------

_OPS = ("!=", ">=", "<=", "=", ">", "<", "~")


@dataclass(frozen=True)
class Filter:
    key: str
    op: str
    value: Any


def _shell_took_it(text: str, within_s: float = 10.0) -> str:
    """A hint when a filter without its operator looks like the shell's doing: an unquoted
    ``grasp_angle_deg>=4.8`` reaches us as ``grasp_angle_deg`` and the shell makes a file
    ``=4.8`` in the working folder (``>`` redirects), just now."""
    if not re.fullmatch(r"\s*[A-Za-z_][\w.]*\s*", text):
        return ""
    now = time.time()
    try:
        fresh = sorted(e.name for e in os.scandir(".") if e.is_file() and now - e.stat().st_mtime < within_s
                       and (e.name.startswith("=") or re.fullmatch(r"[-+\d.eE]+", e.name)))
    except OSError:
        return ""
    if not fresh:
        return ""
    return (f"; the shell took an unquoted > or < (a file {fresh[0]!r} just appeared here; remove it): "
            f"quote the filter, e.g. '{text.strip()}{'>=' if fresh[0].startswith('=') else '>'}{fresh[0].lstrip('=')}'")


def parse_filter(text: str) -> Filter:
    """``key OP value`` with OP one of = != > >= < <= ~ (a glob); keys are :data:`COLUMNS` or
    ``hand.<parameter>``. A wrong key or operator is an InputError naming it and the known keys."""
    m = re.match(r"^\s*([A-Za-z_][\w.]*)\s*(!=|>=|<=|=|>|<|~)\s*(.*?)\s*$", text)
    if not m:
        raise InputError(f"filter {text!r}: expected KEY OP VALUE with OP one of {' '.join(_OPS)} "
                         f"(e.g. 'grasp_angle_deg>=4.8', quoted)" + _shell_took_it(text))
    key, op, raw = m.groups()
    if key.startswith("hand."):
        kind = "float"
    elif key in COLUMNS:
        kind = COLUMNS[key][0]
    else:
        raise InputError(f"filter {text!r}: unknown key {key!r}; known: {', '.join(COLUMNS)}, hand.<parameter>")
    if kind == "json":
        raise InputError(f"filter {text!r}: {key} is a list or map; filter on faults, suspensions or hand.<parameter>")
    if op == "~" and kind != "text":
        raise InputError(f"filter {text!r}: ~ (a glob) needs a text key, not {key} ({kind})")
    value: Any = raw
    if kind in ("int", "float"):
        try:
            value = int(raw) if kind == "int" else float(raw)
        except ValueError:
            raise InputError(f"filter {text!r}: {key} takes a number, not {raw!r}") from None
    return Filter(key, op, value)


# ---- the database ----------------------------------------------------------------------------

class Catalog:
    """The catalogue at ``url`` (:func:`catalog_url`): :meth:`index` files, :meth:`query`
    rows, :meth:`show` one."""

    def __init__(self, url: str | None = None, create: bool = True):
        import sqlalchemy as sa

        self.url = catalog_url(url)
        if self.url.startswith("sqlite:///"):
            db = Path(self.url.removeprefix("sqlite:///"))
            if not db.exists() and not create:
                raise InputError(f"{db}: no catalogue here (index runs into it first: lmee runs index PATH)")
            db.parent.mkdir(parents=True, exist_ok=True)
        # SQLite: wait up to 30 s for another writer (as the queue does), not the driver's 5 s
        self.engine = sa.create_engine(self.url, **({"connect_args": {"timeout": 30}}
                                                    if self.url.startswith("sqlite:") else {}))
        if self.engine.dialect.name == "sqlite":
            @sa.event.listens_for(self.engine, "connect")
            def _wal(conn, _):                      # readers never block the writer; a crash loses no row
                sqlite_wal(conn)
                conn.execute("PRAGMA synchronous=NORMAL")
        types = {"text": sa.Text, "int": sa.BigInteger, "float": sa.Float, "json": sa.JSON}
        self.meta = sa.MetaData()
        self.runs = sa.Table("runs", self.meta, *[
            sa.Column(k, types[t](), primary_key=(k == "path")) for k, (t, _) in COLUMNS.items()])

        def migrate(conn):                           # a catalogue of an older lmee: its new columns added
            have = {c["name"] for c in sa.inspect(conn).get_columns("runs")}
            added = [col for col in self.runs.columns if col.name not in have]
            for col in added:
                conn.execute(sa.text(f'ALTER TABLE runs ADD COLUMN {col.name} '
                                     f'{col.type.compile(dialect=self.engine.dialect)}'))
            if added:                                # and every row read again by the next index
                conn.execute(self.runs.update().values(mtime_ns=None))

        create_tables(self.engine, self.meta, migrate)

    def index(self, paths: Iterable[Path], progress=None, verify: str = "new") -> dict[str, int]:
        """Add or update the rows of ``paths``; unchanged files (size and mtime) are skipped.
        Paths are compared as the rows hold them (resolved), so a run given by a relative path
        is the same row. A file that vanished before it was read is ``missing`` (its row kept;
        none made for a file never catalogued). ``verify``: ``new`` (default) checks the chunk
        CRCs of every file read (new or changed), ``all`` those of unchanged files too (a disk
        that rots), ``none`` none. Returns counts: added, updated, unchanged, unreadable (and
        corrupt), missing; ``problems`` lists (path, state, reason) of the files that could
        not be read or are damaged."""
        import sqlalchemy as sa

        paths = [Path(p).resolve() for p in paths]
        t = self.runs
        with self.engine.connect() as conn:
            known = {r.path: (r.size, r.mtime_ns) for r in conn.execute(sa.select(t.c.path, t.c.size, t.c.mtime_ns))}
        if verify not in ("new", "all", "none"):
            raise ValueError(f"verify must be new, all or none, got {verify!r}")
        out: dict = {"added": 0, "updated": 0, "unchanged": 0, "unreadable": 0, "missing": 0, "problems": []}
        for i, p in enumerate(paths):
            try:
                st = p.stat()
                if known.get(str(p)) == (st.st_size, st.st_mtime_ns):
                    out["unchanged"] += 1
                    bad = verified_state(p) if verify == "all" else None
                    if bad is not None:
                        with self.engine.begin() as conn:
                            conn.execute(t.update().where(t.c.path == str(p)).values(state=bad[0], reason=bad[1]))
                        out["unreadable"] += 1
                        out["problems"].append((str(p), *bad))
                    continue
                row = run_row(p, verify=verify != "none")
                if row["state"] == "unreadable" and not p.exists():
                    raise FileNotFoundError(str(p))
            except FileNotFoundError:                # vanished while the index ran
                if str(p) in known:
                    with self.engine.begin() as conn:
                        conn.execute(t.update().where(t.c.path == str(p)).values(state="missing"))
                out["missing"] += 1
                continue
            try:
                with self.engine.begin() as conn:    # one transaction per file
                    if str(p) in known:
                        conn.execute(t.update().where(t.c.path == str(p)).values(**row))
                        out["updated"] += 1
                    else:
                        conn.execute(t.insert().values(**row))
                        out["added"] += 1
            except sa.exc.IntegrityError:            # another process added it meanwhile: ours is newer
                with self.engine.begin() as conn:
                    conn.execute(t.update().where(t.c.path == str(p)).values(**row))
                out["updated"] += 1
            if row["state"] in ("unreadable", "corrupt"):
                out["unreadable"] += 1
                out["problems"].append((str(p), row["state"], row["reason"]))
            if progress is not None:
                progress(i + 1, len(paths))
        return out

    def set_state(self, path, state: str, reason: str | None) -> None:
        """A row's state and reason (a file found damaged where it was read: ``corrupt``)."""
        t = self.runs
        with self.engine.begin() as conn:
            conn.execute(t.update().where(t.c.path == str(path)).values(state=state, reason=reason))

    def mark_missing(self, under: Iterable[Path]) -> int:
        """Rows of files under these folders (or these files) that are gone: ``missing``, kept."""
        import sqlalchemy as sa

        t = self.runs
        n = 0
        prefixes = [str(Path(u).resolve()) for u in under]
        with self.engine.begin() as conn:
            for r in conn.execute(sa.select(t.c.path, t.c.state)).all():
                if r.state != "missing" and any(r.path == pre or r.path.startswith(pre.rstrip("/") + "/")
                                                for pre in prefixes) and not Path(r.path).exists():
                    conn.execute(t.update().where(t.c.path == r.path).values(state="missing"))
                    n += 1
        return n

    def _where(self, f: Filter):
        t = self.runs
        if f.key.startswith("hand."):
            col = t.c.hand[f.key].as_float()
        else:
            col = t.c[f.key]
        if f.op == "~":                         # a glob: * any text, ? one character, case-sensitive
            if self.engine.dialect.name == "sqlite":
                return col.op("GLOB")(f.value)
            like = f.value.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
            return col.like(like.replace("*", "%").replace("?", "_"), escape="\\")
        ops = {"=": col.__eq__, "!=": col.__ne__, ">": col.__gt__, ">=": col.__ge__, "<": col.__lt__, "<=": col.__le__}
        return ops[f.op](f.value)

    def query(self, filters: Iterable[Filter] = (), since: str | None = None, until: str | None = None,
              columns: Iterable[str] | None = None) -> list[dict]:
        """Rows matching every filter (and a start time in [since, until)), oldest first."""
        import sqlalchemy as sa

        t = self.runs
        cols = [t.c[c] for c in (columns or COLUMNS)]
        q = sa.select(*cols)
        for f in filters:
            q = q.where(self._where(f))
        if since:
            q = q.where(t.c.start_utc >= _iso(since))
        if until:
            q = q.where(t.c.start_utc < _iso(until))
        q = q.order_by(t.c.start_ns, t.c.path)
        with self.engine.connect() as conn:
            return [dict(r._mapping) for r in conn.execute(q)]

    def show(self, run: str) -> list[dict]:
        """Rows whose run id or path is ``run`` (a path: resolved)."""
        import sqlalchemy as sa

        t = self.runs
        p = str(Path(run).resolve()) if os.sep in run or run.endswith(".mcap") else None
        q = sa.select(t).where(sa.or_(t.c.run_id == run, t.c.path == (p or run)))
        with self.engine.connect() as conn:
            return [dict(r._mapping) for r in conn.execute(q)]

    def count(self) -> int:
        import sqlalchemy as sa

        with self.engine.connect() as conn:
            return int(conn.execute(sa.select(sa.func.count()).select_from(self.runs)).scalar())


def _iso(text: str) -> str:
    """A --since/--until value (a date or an ISO date-time, UTC) as the catalogue's start_utc."""
    import datetime as dt

    try:
        d = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise InputError(f"--since/--until {text!r}: expected a date or date-time, e.g. 2026-03-01 or "
                         "2026-03-01T12:00") from None
    if d.tzinfo is not None:
        d = d.astimezone(dt.timezone.utc).replace(tzinfo=None)
    return d.strftime("%Y-%m-%dT%H:%M:%S.") + f"{d.microsecond // 1000:03d}Z"


def jsonable(row: dict) -> dict:
    """A row for ``--json``: NaN as null."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}
