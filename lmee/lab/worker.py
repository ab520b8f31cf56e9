"""The queue worker: runs each queued campaign as the Snakemake workflow, one at a time.

Per item: the merged campaign config is written beside the queue, the workflow runs in its
own process group (same profile as ``make reproduce``) with its log kept with the item,
and makes the HTML report once it is done; the item ends completed, failed (its policy:
``stop`` puts it back at the front and stops the worker, ``continue`` goes on; ``--retries``
first), aborted (``lmee queue abort``, SIGTERM, Ctrl-C) or interrupted (found running with a
dead worker when a worker starts, or its lease expired). Every process of an item carries
``LMEE_QUEUE_ITEM`` in its environment, so the worker finds them all to stop them, and clears
Snakemake's lock only when none is alive. The worker holds the rig lock; its acquisition jobs inherit it.

Under faults (docs/explanation/reliability.md): every write about an attempt is fenced (the
queue applies it only while the attempt is running and held by this worker); a worker that lost
its lease stops its item by the abort path and writes no outcome (:class:`LeaseLost`); the
database away is waited out within the lease; an unexpected error fails the attempt, not the
worker; a full disk fails the attempt in one line and pauses the rig.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from lmee.errors import InputError
from lmee.lab import ITEM_ENV, LIVE_ENV, STATUS_ENV, riglock   # the names the runs share, defined once
from lmee.lab.notify import NotifySettings, notify
from lmee.lab.queue import Queue, QueueUnavailable, after_failure
from lmee.lab.schedule import due, item_name
from lmee.processes import die_with_parent, pid_alive, processes_with_env

log = logging.getLogger(__name__)

__all__ = ["Worker", "item_processes", "ITEM_ENV", "STATUS_ENV"]


def item_processes(token: str) -> list[int]:
    """Pids of live processes whose environment has ``LMEE_QUEUE_ITEM=token``."""
    return processes_with_env(ITEM_ENV, token)


def run_file_state(path: Path) -> str:
    """A run file's state by its name: ``part`` (recording, or left by a stop: ``lmee recover``
    reads it), ``crashed`` (a part file a later acquisition set aside), ``failed``
    (``NAME.failed.mcap``, ``NAME.failed-N.mcap``) or ``completed``."""
    name = path.name
    if name.endswith(".part.mcap"):
        return "part"
    m = re.search(r"\.(failed|crashed)(-\d+)?\.mcap$", name)
    return m.group(1) if m else "completed"


def written_since(folder: Path, pattern: str, since: float) -> list[Path]:
    """The files of ``folder`` matching ``pattern`` (``**`` for subfolders) written since
    ``since`` (epoch seconds; a second's slack for coarse file times): what an attempt that
    started then wrote there (none where the folder is not there)."""
    out = []
    with contextlib.suppress(OSError):
        for f in sorted(folder.glob(pattern)):
            with contextlib.suppress(OSError):
                if f.stat().st_mtime >= since - 1.0:
                    out.append(f)
    return out


def attempt_run_files(runs: Path, since: float) -> list[tuple[str, str, int]]:
    """The run files (path, state, bytes) in the folder ``runs`` written since ``since``: what
    an attempt that started then recorded."""
    out = []
    for f in written_since(runs, "*.mcap", since):
        with contextlib.suppress(OSError):
            out.append((str(f), run_file_state(f), f.stat().st_size))
    return out


#: how often the worker publishes its acquisition's status into the queue (when it changed)
PUBLISH_S = 0.5
#: the longest a rig check and a ``snakemake --unlock`` may take (a stuck one is killed)
RIG_CHECK_TIMEOUT_S = 120.0
UNLOCK_TIMEOUT_S = 60.0
#: what Snakemake logs as it starts the report of --report-after-run (the workflow done)
_REPORT_STARTED = "Creating report..."
#: what Snakemake says when another run's lock covers the workflow's files
_LOCKED = "LockException"
_FAILED_RULE = re.compile(r"^Error in rule (\S+):", re.M)


class LeaseLost(Exception):
    """The worker no longer holds its attempt's lease (its renewal refused, none landed for as
    long as the lease lasts, or a fenced write refused): the item's processes are stopped by
    the abort path and no outcome is written; the queue's lease watch has ended (or will end)
    the attempt ``interrupted``."""


@dataclass(frozen=True)
class DesignOutcome:
    """What an adaptive step's ``lmee design`` gave: its document, or why it was stopped
    (an abort, a signal), or why it failed; exactly one is set."""
    design: dict | None = None
    aborted: str | None = None
    error: str | None = None


class Worker:
    """One worker per queue (and per rig). ``clock`` and ``sleep`` are injectable for tests."""

    def __init__(self, queue: Queue, repo: str | os.PathLike, profile: str = "workflow/profiles/default",
                 notify_settings: NotifySettings | None = None, clock=time.time, sleep=time.sleep,
                 poll_s: float = 0.2, python: str = sys.executable, stop_timeout_s: float = 30.0,
                 live: str | None = None, rig_check: bool = True, workdir: str | os.PathLike | None = None,
                 rigs: list[str] | None = None):
        self.queue, self.repo, self.profile = queue, Path(repo).resolve(), profile
        # the rigs this worker serves, by name (None: the rigs of the queue whose rig config file
        # this PC has, :meth:`rigs_here`)
        self.rigs = sorted(set(rigs)) if rigs else None
        self._here: dict[int, str | None] = {}     # pending item id -> its rig, if this PC has its rig file
        self.worker_id: int | None = None
        self._attempt: int | None = None         # the running item's attempt (its lease renewed)
        self._renewed_at = 0.0                   # (monotonic) when its lease's last renewal landed
        self._lost: str | None = None            # why its lease is lost (None: held)
        # Snakemake's working directory: its .snakemake/ (metadata, locks) and relative results
        # paths; the checkout unless told otherwise (``lmee queue run --workdir``)
        self.workdir = Path(workdir).resolve() if workdir is not None else self.repo
        self.notify_settings = notify_settings
        self.clock, self.sleep, self.poll_s = clock, sleep, poll_s
        self.python, self.stop_timeout_s = python, stop_timeout_s
        self.dir = queue.path.with_name(queue.path.name + ".d")
        self.status_file = self.dir / ("status.json" if self.rigs is None else f"status-{'+'.join(self.rigs)}.json")
        self.live = live                       # [HOST:]PORT: each acquisition serves the live view there
        self.rig_check = rig_check             # `lmee rig check` before each item that acquires
        self._signal: int | None = None
        self.current = None

    # -- locks and signals
    def _worker_lock(self):
        """One worker per queue on this PC, or with ``--rig``, one per rig of the queue."""
        if self.rigs is None:
            return riglock.hold(self.queue.path.with_name(self.queue.path.name + ".worker.lock"),
                                f"lmee queue worker of {self.queue.path}", inherit=False)
        stack = contextlib.ExitStack()
        for rig in self.rigs:
            stack.enter_context(riglock.hold(self.queue.path.with_name(f"{self.queue.path.name}.worker-{rig}.lock"),
                                             f"lmee queue worker of {self.queue.path} for rig {rig}", inherit=False))
        return stack

    def _hold(self, attempt: int | None) -> None:
        """The attempt whose lease this worker now holds (None: none), as it was just taken."""
        self._attempt, self._lost, self._renewed_at = attempt, None, time.monotonic()

    def _lose(self, attempt: int, why: str) -> None:
        """The lease of ``attempt`` is lost (said once; the item's watch stops its processes)."""
        if self._attempt == attempt and self._lost is None:
            self._lost = why

    def _lapsed(self) -> None:
        """The running attempt's lease is lost when no renewal has landed for as long as it
        lasts (this PC frozen, the database away): looked at by the lease thread and by the
        item's watch, so that a worker woken from a stop knows at its first look."""
        from lmee.lab.queue import LEASE_S

        attempt, since = self._attempt, time.monotonic() - self._renewed_at
        if attempt is not None and self._lost is None and since >= LEASE_S:
            self._lose(attempt, f"no renewal landed for {since:.1f} s, as long as the lease lasts ({LEASE_S:g} s)")

    def _check_lease(self) -> None:
        """Raise :class:`LeaseLost` if the running attempt's lease is lost (:meth:`_lapsed` too)."""
        self._lapsed()
        if self._lost is not None:
            raise LeaseLost(self._lost)

    def _renewing(self):
        """Two threads, whatever the worker's own thread waits on (a rig check, a report): one
        renews the worker's registration and its running item's lease every RENEW_S and looks at
        the others' leases; one publishes what the acquisition says (at most every PUBLISH_S) —
        apart, so that a publish waiting on the database never holds up a renewal. A renewal
        refused, a publish refused, or no renewal landed for as long as the lease lasts (this
        PC frozen, the database away): the lease is lost (:meth:`_lose`)."""
        import threading

        from lmee.lab.queue import RENEW_S

        stop = threading.Event()

        def renew():
            last = time.monotonic()
            while not stop.wait(min(PUBLISH_S, RENEW_S)):
                attempt = self._attempt
                self._lapsed()      # (first: a worker waking from a stop past its lease must not renew it back)
                if time.monotonic() - last < RENEW_S:
                    continue
                last = time.monotonic()
                held_attempt = attempt if self._lost is None else None
                try:
                    held = self.queue.renew(self.worker_id, held_attempt)
                except Exception as exc:        # noqa: BLE001 - the database away: said, tried again
                    log.warning("could not renew the worker's lease: %s", exc)
                    continue
                if held_attempt is not None and held_attempt == self._attempt:
                    if held:
                        self._renewed_at = time.monotonic()
                    else:
                        self._lose(held_attempt, "the queue refused its renewal: the attempt is no longer running "
                                                 "under this worker (its lease passed)")
                try:
                    if self._attempt is not None:
                        # another worker's expired lease, while this one runs an item (its
                        # loop looks only between items, and every worker may be busy)
                        self._interrupt_expired(busy=True)
                except Exception as exc:        # noqa: BLE001
                    log.warning("could not look at the other workers' leases: %s", exc)

        def publish():
            published = None
            while not stop.wait(PUBLISH_S):
                attempt = self._attempt
                # what the acquisition says, into the queue for a server on another PC
                run = self._read_status() if attempt is not None and self._lost is None else None
                if run == published:
                    continue
                try:
                    if not self.queue.publish_run(self.worker_id, run, attempt):
                        self._lose(attempt, "the queue refused its run's status: the attempt is no longer running "
                                            "under this worker (its lease passed)")
                    published = run
                except Exception as exc:        # noqa: BLE001 - the database away: tried again
                    log.debug("could not publish the run's status: %s", exc)

        for target, name in ((renew, "lmee-worker-lease"), (publish, "lmee-worker-publish")):
            threading.Thread(target=target, name=name, daemon=True).start()
        return stop

    def rigs_here(self) -> list[str]:
        """Without ``--rig``: the rigs of the pending items whose rig config file (the item's
        ``rig_config``, else ``config/rigs/RIG.yaml`` of this checkout) is on this PC — the rigs
        this PC can drive; another PC's rig, whose file is not here, is left to its worker.
        Each item's file is looked at once."""
        from lmee.campaign import campaign_rig_file

        pending = self.queue.pending_rigs()
        for iid in [i for i in pending if i not in self._here]:
            try:
                cfg = self.queue.get(iid).config
            except InputError:                  # (removed meanwhile)
                continue
            here = cfg.get("archive") is not None or campaign_rig_file(cfg, self.repo).is_file()
            self._here[iid] = pending[iid] if here else None
        self._here = {i: r for i, r in self._here.items() if i in pending}
        return sorted({r for r in self._here.values() if r is not None})

    def _flag(self, key: str):
        """A control flag for this worker: the queue's, or one for any of its rigs (``KEY:RIG``)."""
        return self.queue.flag(key) or any(self.queue.flag(f"{key}:{r}") for r in (self.rigs or ()))

    def _clear_flag(self, key: str) -> None:
        self.queue.set_flag(key, None)
        for r in self.rigs or ():
            self.queue.set_flag(f"{key}:{r}", None)

    def _on_signal(self, signum, frame):
        self._signal = signum
        log.warning("%s: the current item is aborted and the worker stops", signal.Signals(signum).name)

    # -- the loop
    def run(self, until_empty: bool = False) -> int:
        """Run items until stopped (``until_empty``: until the queue is empty). Exit status:
        0 stopped or empty, 1 an item failed under ``stop``, 130/143 a signal."""
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / "items").mkdir(exist_ok=True)
        (self.dir / "logs").mkdir(exist_ok=True)
        try:
            wl = self._worker_lock()
            wl.__enter__()
        except riglock.RigBusy as exc:
            what = "runs this queue" if self.rigs is None else f"serves rig {', '.join(self.rigs)} of this queue"
            raise InputError(f"a worker already {what}: {exc}") from None
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            from lmee import __version__

            self.worker_id = self.queue.register_worker(self.rigs, __version__, str(self.status_file), live=self.live)
            renewing = self._renewing()
            if self.rigs is None:
                self.queue.set_flag("worker", {"pid": os.getpid(), "since": self.clock()})
            self.recover()
            return self._loop(until_empty)
        finally:
            if self._attempt is not None:
                # a worker that cannot go on (an error outside any item's handling): its attempt
                # ended now, not left running until its lease passes
                self._end_held_attempt("the worker exited while it ran")
            if self.worker_id is not None:
                renewing.set()
            for s, h in old.items():
                signal.signal(s, h)
            with contextlib.suppress(Exception):
                if self.rigs is None:
                    self.queue.set_flag("worker", None)
                if self.worker_id is not None:
                    self.queue.unregister_worker(self.worker_id)
            wl.__exit__(None, None, None)

    def _loop(self, until_empty: bool) -> int:
        away = None
        while True:
            if self._signal is not None:
                return 128 + self._signal
            try:
                step = self._loop_step(until_empty)
            except QueueUnavailable as exc:
                if away is None:
                    log.warning("%s; the worker waits for it", exc)
                away = away or time.monotonic()
                self.sleep(max(self.poll_s, 1.0))
                continue
            if away is not None:
                log.info("the lab's database answers again (after %.1f s)", time.monotonic() - away)
                away = None
            if step is not None:
                return step

    def _loop_step(self, until_empty: bool) -> int | None:
        """One turn of the worker's loop: schedules, leases, control, at most one item; an exit
        status to stop with, or None to go on."""
        self.fire_schedules()
        self._interrupt_expired()
        if self._flag("stop"):
            self._clear_flag("stop")
            log.info("stop requested: the worker exits")
            return 0
        if self._flag("paused"):
            self.sleep(self.poll_s)
            return None
        rigs = self.rigs if self.rigs is not None else self.rigs_here()
        taken = self.queue.take(rigs, os.getpid(), self.worker_id, skip=self.queue.paused_rigs()) if rigs else None
        if taken is None:
            if until_empty and not (rigs and self.queue.items(("pending",), rigs)):
                return 0
            self.sleep(self.poll_s)
            return None
        item, attempt = taken
        self._hold(attempt)
        status = self.run_item(item, attempt)       # (what escapes it: run() ends the attempt as it exits)
        self._hold(None)
        if status == "failed-stop":
            log.error("item %d (%s) failed; policy stop: it is back at the front and the worker stops",
                      item.id, item.name)
            return 1
        if status == "aborted" and self._signal is not None:
            return 128 + self._signal
        return None

    # -- schedules
    def fire_schedules(self) -> list[int]:
        """Add each due occurrence of every enabled schedule once; returns the new item ids."""
        added = []
        now = self.clock()
        for s in self.queue.schedules():
            if not s["enabled"]:
                continue
            since = s["last_fired"] if s["last_fired"] is not None else s["created"]
            for t in due(s["cron"], s["timezone"], since, now, s["catchup"]):
                name = item_name(s["name"], t, s["timezone"])
                iid = self.queue.fire(s, t, name, now)      # None: another scheduler queued this firing
                if iid is not None:
                    added.append(iid)
                    log.info("schedule %d: queued %s (item %d)", s["id"], name, iid)
            if now > since:
                self.queue.update_schedule(s["id"], last_fired=max(now, s["last_fired"] or now))
        return added

    # -- one item
    def _token(self, item_id: int) -> str:
        return f"{self.queue.path.resolve()}#{item_id}"

    def _config_file(self, item) -> Path:
        import yaml
        p = self.dir / "items" / f"{item.id}.yaml"
        p.write_text(yaml.safe_dump(item.config, sort_keys=True))
        return p

    def _snakemake(self, cfg: Path, *extra: str) -> list[str]:
        where = [] if self.workdir == self.repo else ["--directory", str(self.workdir)]
        return [self.python, "-m", "snakemake", "--profile", self.profile, *where, "--configfile", str(cfg), *extra]

    def run_item(self, item, attempt: int) -> str:
        """Run one item taken from the queue (``attempt``: its running attempt), holding its
        rig's lock; returns completed, failed, failed-stop, aborted, retry or lease-lost. Its end
        is one line: how it ended, the time taken, the report (or why, and the log).

        Whatever happens while it runs, the worker goes on: a lost lease stops the item's
        processes and writes no outcome (:class:`LeaseLost`); an unexpected error ends the
        attempt ``failed`` with its reason and the traceback in the item's log; the database
        away for longer than the lease is a lost lease. The run files the attempt recorded are
        linked to it however it ended."""
        self._logf = None
        t0 = time.time()
        try:
            outcome = self._run_item_locked(item, attempt)
        except LeaseLost as exc:
            self._stop_after_loss(item)
            log.error("item %d (%s), attempt %d: the lease is lost (%s): its processes are stopped, no outcome is "
                      "written; the queue re-runs the item", item.id, item.name, item.attempts + 1, exc)
            outcome = "lease-lost"
        except Exception as exc:                # noqa: BLE001 - one item's fault is not the worker's
            outcome = self._crashed(item, attempt, exc)
        self._link_runs(item, attempt, t0)
        self._keep_job_logs(item, t0)
        if outcome != "lease-lost":
            with contextlib.suppress(QueueUnavailable):
                self._say_end(item)
        return outcome

    def _stop_after_loss(self, item) -> None:
        """The item's processes stopped by the abort path (the hand stopped and disabled by the
        runner, the run file finished as ``.failed`` or left as a part)."""
        cfg = self.dir / "items" / f"{item.id}.yaml"
        self.stop_item(self._token(item.id), cfg if cfg.exists() else None)

    def _crashed(self, item, attempt: int, exc: BaseException) -> str:
        """An unexpected error while the worker handled an item: its processes stopped, the
        traceback into the item's log, the attempt ``failed`` with the reason (under its
        retries and policy); the worker goes on."""
        import traceback

        from lmee.diskspace import disk_full_line, is_disk_full

        why = f"the worker failed while it ran the item: {type(exc).__name__}: {exc}"
        logf = self._logf or self.dir / "logs" / f"item{item.id}-attempt{item.attempts + 1}.log"
        if not is_disk_full(exc):
            log.error("item %d (%s): %s", item.id, item.name, why)
            with contextlib.suppress(OSError), open(logf, "a") as out:
                out.write(f"lmee queue worker: {why}\n{traceback.format_exc()}")
        with contextlib.suppress(Exception):
            self._stop_after_loss(item)
        try:
            if is_disk_full(exc):
                where = Path(exc.filename).parent if getattr(exc, "filename", None) else self.dir
                return self._disk_full(item, attempt, None, [], f"{disk_full_line(where)} ({why})", logf)
            return self._failed(item, attempt, None, [], why, logf)
        except LeaseLost as lost:
            log.error("item %d: the lease is lost (%s): no outcome is written", item.id, lost)
            return "lease-lost"

    def _end_held_attempt(self, why: str) -> None:
        """End this worker's running attempt ``interrupted`` (its retries and policy applied),
        if it still holds it."""
        try:
            for a in self.queue.running_attempts():
                if a["id"] == self._attempt and a["worker_id"] == self.worker_id:
                    self.queue.interrupt(a, f"{why} (worker {self.worker_id}, pid {os.getpid()})")
        except Exception as exc:                 # noqa: BLE001 - exiting anyway: its lease ends it then
            log.warning("attempt %s not ended as the worker exits (%s); its lease will end it", self._attempt, exc)

    def _link_runs(self, item, attempt: int, since: float) -> None:
        """Link to the attempt the run files of its campaign written since it started (finished,
        failed, part), whatever the attempt's state: a fenced attempt's too."""
        runs = attempt_run_files(self._campaign_dir(item) / "runs", since)
        if not runs:
            return
        try:
            self.queue.link_runs(attempt, self.worker_id, runs)
        except Exception as exc:                 # noqa: BLE001 - a link is bookkeeping, not the outcome
            log.warning("item %d: could not link its run files to attempt %d: %s", item.id, attempt, exc)

    def _keep_job_logs(self, item, since: float) -> None:
        """A copy of the logs the attempt's jobs wrote (the campaign's ``logs/``, written since it
        started) beside the item's log, as ``item{N}-attempt{K}.jobs/``: the next attempt's jobs
        write theirs anew, and this attempt's story (how its run ended) stays."""
        import shutil

        if self._logf is None:
            return
        logs = self._campaign_dir(item) / "logs"
        dest = self._logf.with_name(self._logf.stem + ".jobs")
        with contextlib.suppress(OSError):
            for f in written_since(logs, "**/*.log", since):
                target = dest / f.relative_to(logs)
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(f, target)

    def _campaign_dir(self, item) -> Path:
        results = Path(item.config.get("results", "results"))
        results = results if results.is_absolute() else self.workdir / results
        return results / str(item.config.get("campaign", ""))

    def _write(self, applied: bool, what: str) -> None:
        """A fenced write that did not apply: the lease is lost."""
        if not applied:
            self._lose(self._attempt, f"the queue refused {what}: the attempt is no longer running under this worker")
            self._check_lease()

    def _outcome(self, item, what: str, write):
        """``write()`` — a fenced write of the attempt's outcome, returning whether it applied
        (first) — made once the database answers: tried again while the lease holds (a database
        away for longer is a lost lease, never a half-written state); a refusal (the lease passed)
        raises :class:`LeaseLost`. Returns what ``write`` returned."""
        while True:
            self._check_lease()
            try:
                got = write()
                break
            except QueueUnavailable as exc:
                log.warning("item %d: %s waits for the database: %s", item.id, what, exc)
                time.sleep(1.0)
        self._write(got[0] if isinstance(got, tuple) else got, what)
        return got

    def _end(self, item, attempt: int, status: str, *args, **kwargs) -> None:
        """The attempt's outcome ``status`` (:meth:`Queue.finish`'s arguments), by :meth:`_outcome`."""
        self._outcome(item, f"its outcome ({status})", lambda: self.queue.finish(
            item.id, attempt, status, *args, worker_id=self.worker_id, **kwargs))

    def _say_end(self, item) -> None:
        ended = self.queue.history(item.id)
        if not ended:
            return
        a = ended[-1]
        took = f" in {a['seconds']:.1f} s" if a["seconds"] is not None else ""
        if a["status"] == "completed":
            log.info("item %d (%s), attempt %d: completed%s; report %s", item.id, item.name, a["attempt"], took,
                     a["report"] or "none (see the log)")
        else:
            log.warning("item %d (%s), attempt %d: %s%s: %s; log %s", item.id, item.name, a["attempt"], a["status"],
                        took, a["message"], a["log"])

    def _run_item_locked(self, item, attempt: int) -> str:
        try:
            lock = riglock.rig_lock_path(riglock.rig_identity_of_campaign(item.config, self.repo))
            with riglock.hold(lock, f"lmee queue worker of {self.queue.path}, item {item.id}", inherit=False):
                return self._run_item(item, attempt)
        except riglock.RigBusy as exc:
            self._end(item, attempt, "failed", None, message=f"the rig is busy: {exc}", requeue="front")
            log.error("item %d: %s; it stays at the front, the worker stops", item.id, exc)
            return "failed-stop"

    def _run_item(self, item, attempt: int) -> str:
        cfg = self._config_file(item)
        # named by the item's own attempt number, as history numbers them (1, 2, ...); a name an
        # older queue's log already has (they were numbered by the attempt's row) gets the row too
        logf = self.dir / "logs" / f"item{item.id}-attempt{item.attempts + 1}.log"
        if logf.exists():
            logf = logf.with_name(f"item{item.id}-attempt{item.attempts + 1}-{attempt}.log")
        self._logf = logf
        token = self._token(item.id)
        env = {**os.environ, ITEM_ENV: token, riglock.OWNER_ENV: str(os.getpid()),
               STATUS_ENV: str(self.status_file), **({LIVE_ENV: self.live} if self.live else {})}
        t0 = self.clock()
        self._write(self.queue.set_attempt(attempt, self.worker_id, log=str(logf)), "the attempt's log")
        with contextlib.suppress(FileNotFoundError):
            self.status_file.unlink()               # the last run's status is not this one's
        short = self._space_short(item)
        if short:
            return self._disk_full(item, attempt, None, [], short, logf)
        failed_checks = self._check_rig(item, logf, env) if self.rig_check else []
        if failed_checks:
            why = "rig check failed: " + "; ".join(failed_checks)
            log.error("item %d: %s", item.id, why)
            return self._failed(item, attempt, None, [], why, logf)
        self.current = {"item": item.id, "attempt": attempt, "name": item.name, "since": t0}
        log.info("item %d (%s): started, log %s", item.id, item.name, logf)
        campaign_dir = self._campaign_dir(item)
        report = campaign_dir / "report.html"
        started = time.time()
        if self.unlock_if_stale(token, cfg, quiet=True):
            # a lock that no live Snakemake holds (an earlier attempt's, its processes killed with
            # its worker or its PC's power): cleared before the workflow starts (a start on it
            # fails at once: a Snakemake start of ~2 s for nothing)
            log.warning("item %d: a workflow lock that no live Snakemake holds (an earlier attempt's) was "
                        "cleared before the workflow started", item.id)
        code, aborted = self._workflow(item, attempt, cfg, report, logf, env, token)
        if code != 0 and not aborted and _LOCKED in logf.read_text(errors="replace") \
                and self.unlock_if_stale(token, cfg):
            # the same, made between that look and the start (its workflow since gone); a live
            # workflow's lock (another worker's item in this working directory) is left: a failure
            log.warning("item %d: the workflow lock of an earlier attempt, whose processes are gone, was "
                        "cleared; the workflow runs again", item.id)
            code, aborted = self._workflow(item, attempt, cfg, report, logf, env, token)
        self.current = None
        text = logf.read_text(errors="replace")
        failed_jobs = sorted(set(_FAILED_RULE.findall(text)))
        if aborted:
            self._end(item, attempt, "aborted", code, failed_jobs, message=aborted)
            self._notify(item, "aborted", code, failed_jobs, aborted, None, logf)
            return "aborted"
        # Snakemake starts the report only once every job is done: an exit other than 0 after
        # that is the report's, not the workflow's
        workflow_done = code == 0 or (not failed_jobs and _REPORT_STARTED in text)
        if workflow_done:
            msg = f"completed in {self.clock() - t0:.1f} s"
            if code != 0 or not report.is_file() or report.stat().st_mtime < started - 1:
                msg += "; the HTML report failed (see the log)"
                report = None
            if item.adaptive:
                return self._adaptive_step(item, attempt, campaign_dir, msg, report, logf, env, token)
            self._end(item, attempt, "completed", 0, message=msg, report=str(report) if report else None)
            self._notify(item, "completed", 0, [], msg, report, logf)
            return "completed"
        why = f"the workflow exited {code}" + (f" (failed: {', '.join(failed_jobs)})" if failed_jobs else "")
        self.unlock_if_stale(token, cfg)
        full = self._disk_full_in_logs(item, logf, started)
        if full:
            return self._disk_full(item, attempt, code, failed_jobs, f"{full} ({why})", logf)
        return self._failed(item, attempt, code, failed_jobs, why, logf)

    def _workflow(self, item, attempt: int, cfg: Path, report: Path, logf: Path, env: dict, token: str):
        """The item's Snakemake, watched (abort, signals) to its end; (exit code, why aborted or None)."""
        with open(logf, "ab") as out:
            # the HTML report made by the same Snakemake once the workflow is done (a second
            # invocation would parse the workflow and build its DAG again: ~3 s of CPU an item)
            p = subprocess.Popen(self._snakemake(cfg, "--report", str(report), "--report-after-run"), cwd=self.repo,
                                 stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                 start_new_session=True, preexec_fn=die_with_parent)
            try:
                self._write(self.queue.set_attempt(attempt, self.worker_id, log=str(logf), workflow_pid=p.pid),
                            "the workflow's pid")
            except QueueUnavailable as exc:              # (bookkeeping: the run goes on)
                log.warning("item %d: the workflow's pid is not recorded: %s", item.id, exc)
            aborted = self._watch(p, item, token, cfg)
            return p.wait(), aborted

    # -- adaptive campaigns
    def _adaptive_step(self, item, attempt: int, campaign_dir: Path, msg: str, report, logf: Path, env: dict,
                       token: str) -> str:
        """After an adaptive item's campaign: identify's fit → the decision (lmee.analysis.adaptive)
        → ``lmee design`` in its own process (abort and signals stop it like the workflow) → the
        next step queued at the front, the step recorded and the attempt ended in one
        transaction."""
        import shutil

        from lmee.analysis import adaptive as A
        from lmee.campaign import plan_runs, validate_campaign
        from lmee.errors import ConfigError

        try:
            full = validate_campaign(item.config, self.repo / "workflow" / "schemas" / "config.schema.yaml",
                                     where=f"queue item {item.id}")
        except ConfigError as exc:
            return self._failed(item, attempt, None, [], f"adaptive step: {exc}", logf)
        spec, runs = full["adaptive"], len(plan_runs(full))
        k = len(spec["history"]) + 1
        where = campaign_dir / "adaptive"
        where.mkdir(parents=True, exist_ok=True)
        try:
            doc = json.loads((campaign_dir / "fit.json").read_text())
            if not A.is_finite_fit(doc):
                raise ValueError("an interval is not finite")
        except (OSError, ValueError, KeyError, TypeError) as exc:
            return self._failed(item, attempt, None, [], f"adaptive step {k}: no usable fit in {campaign_dir}/fit.json "
                                f"({exc})", logf)
        fit_copy = where / f"step{k}-fit.json"        # fit.json is rewritten by the next step; this one stays
        shutil.copyfile(campaign_dir / "fit.json", fit_copy)
        step = A.decide(doc, spec, runs)
        design_path = None
        if step.decision == "design":
            design_path = where / f"step{k}-design.json"
            got = self._design(item, full, spec, runs, fit_copy, design_path, logf, env, token)
            if got.aborted:
                why = (f"{got.aborted} between adaptive steps (during step {k}'s design): the runs and "
                       "the report are kept, no next step was queued (queue the campaign again to go on from them)")
                self._end(item, attempt, "aborted", 0, message=why, report=str(report) if report else None)
                self._notify(item, "aborted", 0, [], why, report, logf)
                return "aborted"
            if got.error:
                return self._failed(item, attempt, None, [], f"adaptive step {k}: {got.error}", logf)
            step = A.decide(doc, spec, runs, got.design)
        est = doc["fit"]["estimate"]
        record = {"step": k, **step.as_dict(), "targets": spec["targets"], "max_runs": spec["max_runs"],
                  "estimate": est, "fit": str(fit_copy), "design": str(design_path) if design_path else None}
        child_cfg = A.next_config(item.config, step, est) if step.decision == "next" else None
        message = f"{msg}; adaptive step {k}: " + ("" if child_cfg else "the campaign ends: ") + step.reason
        base = re.sub(r" step \d+$", "", item.name)
        _, child = self._outcome(item, "its adaptive step", lambda: self.queue.finish_step(
            item, attempt, record, message, str(report) if report else None, child_cfg, f"{base} step {k + 1}",
            worker_id=self.worker_id))
        if child is not None:
            log.info("item %d: adaptive step %d: %s; queued item %d at the front", item.id, k, step.reason, child)
        else:
            log.info("item %d: adaptive campaign ends (%s): %s", item.id, step.decision, step.reason)
        self._notify(item, "completed", 0, [], message, report, logf)
        return "completed"

    def _design(self, item, full: dict, spec: dict, runs: int, fit: Path, out: Path, logf: Path, env: dict,
                token: str) -> "DesignOutcome":
        """``lmee design --json`` on the step's fit, watched like the workflow."""
        from lmee.analysis.adaptive import runs_left
        from lmee.campaign import campaign_rig_config

        params = Path(full["params"])
        if not params.is_absolute():
            params = (self.workdir / params) if (self.workdir / params).exists() else self.repo / params
        # the rig's joint range (both fingers'): a designed run's sweep must stay inside it
        lims = (campaign_rig_config(full, self.repo).get("hand") or {}).get("limits_deg") or {}
        joint = [f"--joint-limits={max(v[0] for v in lims.values()):g}:{min(v[1] for v in lims.values()):g}"] \
            if lims else []
        cmd = [self.python, "-m", "lmee.cli", "-q", "design", str(fit), "--candidates", spec["candidates"], *joint,
               "--runs", str(runs_left(spec, runs)), "--criterion", spec["criterion"], "--params", str(params),
               "--step", repr(float(full["protocol_step_deg"])), "--frame-every", str(full["frame_every_steps"]),
               "--json"]
        with open(logf, "a") as lf:
            lf.write(f"$ {' '.join(cmd)}\n")
        log.info("item %d: designing the next runs", item.id)
        with open(out, "w") as o, open(logf, "ab") as err:
            p = subprocess.Popen(cmd, cwd=self.repo, stdout=o, stderr=err, stdin=subprocess.DEVNULL, env=env,
                                 start_new_session=True, preexec_fn=die_with_parent)
            aborted = self._watch(p, item, token, None)
            code = p.wait()
        if aborted:
            return DesignOutcome(aborted=aborted)
        if code != 0:
            lines = [x for x in logf.read_text(errors="replace").splitlines() if x.startswith("lmee design")]
            return DesignOutcome(error=f"lmee design exited {code}" + (f": {lines[-1]}" if lines else ""))
        try:
            return DesignOutcome(design=json.loads(out.read_text()))
        except ValueError as exc:
            return DesignOutcome(error=f"lmee design wrote no design ({exc})")

    def _watch(self, p, item, token: str, cfg: Path | None) -> str | None:
        """Wait for an item's process, polling the abort flag and the worker's signals; on
        either stop the item's processes and say why."""
        told = None
        while p.poll() is None:
            try:
                self._check_lease()
            except LeaseLost:
                self.stop_item(token, cfg)
                raise
            told = self._tell_long_suspension(item, told)
            aborted = None
            if self._signal is not None:
                aborted = f"the worker got {signal.Signals(self._signal).name}"
            else:
                try:
                    asked = self.queue.flag_asked(f"abort:{item.id}") or (
                        self.queue.flag_asked("abort") if self.rigs is None else None)
                except QueueUnavailable:            # the run goes on; the lease decides
                    asked = None
                if asked:
                    aborted = f"lmee queue abort (asked by {asked['asked_by']} at {asked['asked_at']})"
            if aborted:
                with contextlib.suppress(QueueUnavailable):
                    self.queue.set_flag("abort", None)
                    self.queue.set_flag(f"abort:{item.id}", None)
                self.stop_item(token, cfg)
                return aborted
            self.sleep(self.poll_s)
        self._check_lease()
        return None

    def _check_rig(self, item, logf: Path, env: dict) -> list[str]:
        """``lmee rig check --json`` on the item's rig (items that acquire); its FAIL lines."""
        import yaml

        c = item.config
        if c.get("archive") is not None:
            return []
        cmd = [self.python, "-m", "lmee.cli", "-q", "rig", "check", "--rig", str(c.get("rig", "sim")), "--json"]
        if c.get("rig_config"):
            cmd += ["--config", str(c["rig_config"])]
        for k, v in (c.get("rig_set") or {}).items():
            cmd += ["--set", f"{k}={v if isinstance(v, str) else yaml.safe_dump(v, default_flow_style=True).strip()}"]
        try:
            p = subprocess.run(cmd, cwd=self.repo, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                               timeout=RIG_CHECK_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            return [f"lmee rig check did not end within {RIG_CHECK_TIMEOUT_S:g} s (killed)"]
        with open(logf, "a") as out:
            out.write(f"$ {' '.join(cmd)}\n{p.stdout}{p.stderr}")
        try:
            doc = json.loads(p.stdout)
        except ValueError:
            return [f"lmee rig check exited {p.returncode}: {(p.stderr.strip().splitlines() or ['no output'])[-1]}"]
        return [f"{x['name']}: {x['detail']}" + (f" (fix: {x['hint']})" if x.get("hint") else "")
                for x in doc["lines"] if not x["ok"]]

    def _failed(self, item, attempt: int, code, failed_jobs: list, why: str, logf: Path) -> str:
        """An attempt failed: retry, or the item's policy (stop: back at the front; continue)."""
        then = after_failure(item.attempts + 1, item.retries, item.on_failure)
        if then == "retry":
            self._end(item, attempt, "failed", code, failed_jobs, message=why + "; retrying", requeue="front")
            log.warning("item %d: %s; retry %d of %d", item.id, why, item.attempts + 1, item.retries)
            return "retry"
        if then == "stop":
            self._end(item, attempt, "failed", code, failed_jobs, message=why + "; policy stop: back at "
                      "the front, the worker stopped", requeue="front")
            self._notify(item, "failed", code, failed_jobs, why, None, logf)
            return "failed-stop"
        self._end(item, attempt, "failed", code, failed_jobs, message=why)
        self._notify(item, "failed", code, failed_jobs, why, None, logf)
        return "failed"

    # -- a full disk
    def _space_short(self, item) -> str | None:
        """Why the item's runs cannot fit (one line, ``disk full: PATH (N MB free): …``), or
        None: the free space of its runs' folder against what its runs not yet recorded are
        expected to take (:func:`lmee.diskspace.run_space`). A campaign that cannot be planned
        here is left to the workflow to refuse."""
        from lmee.campaign import campaign_rig_config, plan_runs, validate_campaign
        from lmee.diskspace import disk_full_line, free_bytes, run_space
        from lmee.plan import protocol_plan

        if item.config.get("archive") is not None:
            return None
        try:
            full = validate_campaign(item.config, self.repo / "workflow" / "schemas" / "config.schema.yaml",
                                     where=f"queue item {item.id}")
            runs_dir = self._campaign_dir(item) / "runs"
            missing = [r for r in plan_runs(full) if not (runs_dir / f"{r.run_id}.mcap").exists()]
            if not missing:
                return None
            frames = sum(protocol_plan(r.grasp_angle_deg, full["protocol_step_deg"], full["frame_every_steps"],
                                       r.rotation_deg).looks + 2 for r in missing)
            cam = campaign_rig_config(full, self.repo).get("camera") or {}
            need = run_space(frames, cam.get("width_px", 640), cam.get("height_px", 480), runs_dir, len(missing))
        except Exception as exc:                 # noqa: BLE001 - the workflow says what is wrong
            log.debug("item %d: its space not estimated: %s", item.id, exc)
            return None
        if free_bytes(runs_dir) >= need.bytes:
            return None
        return f"{disk_full_line(runs_dir)}: its runs need about {need.describe()}; nothing was recorded"

    def _disk_full_in_logs(self, item, logf: Path, since: float) -> str | None:
        """The ``disk full: PATH (N MB free)`` line of a failed workflow (its log, its jobs'
        logs written since it started), or one made here where a log says ENOSPC; else None."""
        from lmee.diskspace import DISK_FULL_RE, disk_full_line

        logs = [logf, *written_since(self._campaign_dir(item) / "logs", "**/*.log", since)]
        enospc = False
        for p in logs:
            try:
                text = p.read_text(errors="replace")
            except OSError:
                continue
            m = DISK_FULL_RE.search(text)
            if m:
                return m.group(0)
            enospc = enospc or "No space left on device" in text or "[Errno 28]" in text
        return disk_full_line(self._campaign_dir(item)) if enospc else None

    def _disk_full(self, item, attempt: int, code, failed_jobs, why: str, logf: Path) -> str:
        """A full disk: the attempt ``failed`` with the line, the item back at the front (its
        recorded runs kept: it goes on with its missing ones), the rig paused and a notification —
        not a night of items failing one after another."""
        rig = item.rig or "-"
        then = (f"; the rig {rig} is paused: free some space, then `lmee queue resume --rig {rig}` (the campaign "
                "goes on with its missing runs)")
        self._end(item, attempt, "failed", code, failed_jobs, message=why + then, requeue="front")
        self.queue.control("pause", rigs=[rig], asked_by=f"lmee queue worker {self.worker_id} (disk full)")
        log.error("item %d (%s): %s%s", item.id, item.name, why, then)
        self._notify(item, "failed", code, failed_jobs, why + then, None, logf)
        return "disk-full"

    def stop_item(self, token: str, cfg: Path | None) -> None:
        """SIGTERM every process of the item (the hand is stopped and disabled by the runner,
        the partial run kept), SIGKILL what is left after ``stop_timeout_s``, then clear a
        stale Snakemake lock."""
        pids = item_processes(token)
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + self.stop_timeout_s
        while time.monotonic() < deadline and any(pid_alive(p) for p in item_processes(token)):
            time.sleep(0.1)
        for pid in item_processes(token):
            log.error("process %d of %s did not stop; killed", pid, token)
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        if cfg is not None:
            self.unlock_if_stale(token, cfg)

    def unlock_if_stale(self, token: str, cfg: Path, quiet: bool = False) -> bool:
        """``snakemake --unlock`` for the item's workflow, only when none of its processes lives
        and the lock is a dead workflow's (:meth:`dead_lock_here`: ``--unlock`` clears every
        lock of the directory, and a live one's — another worker's item, a person's
        Snakemake — is left alone). ``quiet``: the look before an item starts (nothing to say
        when a live workflow holds the lock)."""
        if item_processes(token):
            if not quiet:
                log.warning("%s: processes still alive; the workflow lock is left alone", token)
            return False
        return self.dead_lock_here(quiet=quiet) and self._unlock(token, cfg)

    def dead_lock_here(self, quiet: bool = True) -> bool:
        """Whether this working directory holds a workflow lock that no live Snakemake of this
        PC — a queue item's or a person's (:func:`lmee.processes.snakemakes_in`) — works in:
        then its workflow is dead (its processes died with their worker or the PC's power)."""
        from lmee.processes import snakemakes_in

        locks = self.workdir / ".snakemake" / "locks"
        if not (locks.is_dir() and any(locks.iterdir())):
            return False
        others = snakemakes_in(self.workdir)
        if others and not quiet:
            log.warning("the workflow lock is left alone: a live Snakemake (pid %s) works in %s",
                        ", ".join(map(str, others)), self.workdir)
        return not others

    def _unlock(self, token: str, cfg: Path) -> bool:
        try:
            r = subprocess.run(self._snakemake(cfg, "--unlock"), cwd=self.repo, stdin=subprocess.DEVNULL,
                               capture_output=True, text=True, timeout=UNLOCK_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            log.error("snakemake --unlock for %s did not end within %g s (killed); the lock is left",
                      token, UNLOCK_TIMEOUT_S)
            return False
        log.info("cleared the workflow lock of %s (exit %d)", token, r.returncode)
        return r.returncode == 0

    def recover(self) -> list[int]:
        """At the worker's start: items of its rigs marked running by a worker of this PC that
        is gone (this worker holds the lock of these rigs: any other of this PC is dead) are
        interrupted at once, without waiting for their lease; what is left of their processes
        is stopped. Then every expired lease (:meth:`_interrupt_expired`). Returns the ids."""
        import socket

        out = []
        here = socket.gethostname()
        alive = {w["id"] for w in self.queue.workers() if w["alive"]}
        for a in self.queue.running_attempts():
            mine = self.rigs is None or a["rig"] in self.rigs
            if not mine or a["host"] not in (None, here) or a["worker_id"] == self.worker_id:
                continue                       # (another PC's: its lease decides)
            # with --rig, this worker holds the rig's worker lock: any other worker of this PC for
            # the rig is dead (its pid may be anyone's now: a PC restarted gives pids anew); without,
            # a worker of this PC for another rig set may be alive: by its pid and its renewals
            if self.rigs is None and a["worker_id"] is not None and pid_alive(a["worker_pid"]) \
                    and a["worker_id"] in alive:
                continue
            self._stop_left_over(a)
            done = self.queue.interrupt(a, f"the worker (pid {a['worker_pid']}) died while it ran")
            if done:
                self._say_interrupted(a, "its worker died", done["requeued"])
                out.append(a["item_id"])
        return out + self._interrupt_expired()

    def _stop_left_over(self, a: dict) -> None:
        cfg = self.dir / "items" / f"{a['item_id']}.yaml"
        self.stop_item(self._token(a["item_id"]), cfg if cfg.exists() else None)

    def _say_interrupted(self, a: dict, why: str, requeued: bool = True) -> None:
        took = self.clock() - a["started"] if a["started"] else None
        log.warning("item %d (%s), attempt %d: interrupted%s (%s); %s", a["item_id"], a["name"], int(a["n"]),
                    f" after {took:.1f} s" if took is not None else "", why,
                    "re-queued at the front" if requeued else "not re-queued (policy continue)")

    def _interrupt_expired(self, busy: bool = False) -> list[int]:
        """Attempts whose lease expired, whoever ran them (the queue's rows, not another
        host's pids): interrupted and back at the front; those of this PC's processes stopped.
        ``busy`` (from the lease thread, while this worker runs an item): the left-over processes
        are stopped from a thread of their own, so the renewals go on (a stale workflow lock is
        cleared only where no Snakemake of this PC works: :meth:`unlock_if_stale`)."""
        import socket
        import threading

        out = []
        for a in self.queue.expire_leases():
            if a["host"] == socket.gethostname():
                if busy:
                    threading.Thread(target=self._stop_left_over, args=(a,), name="lmee-worker-stop-left-over",
                                     daemon=True).start()
                else:
                    self._stop_left_over(a)
            self._say_interrupted(a, "its worker stopped renewing its lease", a["requeued"])
            out.append(a["item_id"])
        return out

    def _read_status(self) -> str | None:
        """The acquisition's status file as it is now (None: none yet)."""
        try:
            return self.status_file.read_text() or None
        except OSError:
            return None

    def _tell_long_suspension(self, item, told):
        """A run suspended for longer than the notification threshold: one message per suspension."""
        s = self.notify_settings
        if s is None:
            return told
        try:
            run = json.loads(self.status_file.read_text())
        except (OSError, ValueError):
            return told
        since = run.get("suspended_since")
        if run.get("suspended") and since and since != told and self.clock() - since > s.suspended_after_s:
            self._send(item, {"item": item.id, "name": item.name, "campaign": item.config.get("campaign"),
                              "status": "suspended", "run": run.get("run_id"), "step": run.get("step"),
                              "message": f"suspended for {self.clock() - since:.0f} s: {run['suspended']}"})
            return since
        return told

    def _notify(self, item, status, code, failed_jobs, message, report, logf) -> None:
        if self.notify_settings is None:
            return
        self._send(item, {"item": item.id, "name": item.name, "campaign": item.config.get("campaign"),
                          "status": status, "exit_code": code, "failed_jobs": list(failed_jobs), "message": message,
                          "report": str(report) if report else None, "log": str(logf)})

    def _send(self, item, event: dict) -> None:
        try:
            results = notify(self.notify_settings, event)
        except Exception as exc:       # a notification never fails the item
            log.exception("notification failed")
            results = [("notify", False, f"{type(exc).__name__}: {exc}")]
        for channel, ok, detail in results:
            self.queue.record_notification(item.id, channel, ok, detail)

    def status(self) -> dict:
        """The worker, the current item and what its run is doing (``lmee queue status``)."""
        return status_of(self.queue, self.status_file)


def _alive(w: dict) -> bool:
    """A registered worker is alive by its last renewal; one of this PC also by its pid."""
    import socket

    return w["alive"] and (w["host"] != socket.gethostname() or pid_alive(w["pid"]))


def _run_status(path) -> dict | None:
    """What a worker's acquisition says (its status file, on this PC), while its process lives."""
    try:
        run = json.loads(Path(path).read_text())
    except (OSError, TypeError, ValueError):
        return None
    return run if run.get("pid") and pid_alive(run["pid"]) else None


def _published_run(w: dict) -> dict | None:
    """What a worker's acquisition says: the status it publishes into the queue (read on any
    PC), its status file where the worker publishes none yet (an older worker); on the
    worker's own PC only while the acquisition's process lives."""
    import socket

    if not w.get("run_status"):
        return _run_status(w["status_file"]) if w["host"] == socket.gethostname() else None
    try:
        run = json.loads(w["run_status"])
    except ValueError:
        return None
    if w["host"] == socket.gethostname() and not (run.get("pid") and pid_alive(run["pid"])):
        return None
    return run


def status_of(queue: Queue, status_file: Path | None = None) -> dict:
    """The queue for people (``lmee queue status``): per rig its workers (host, pid, version,
    alive by their last renewal), its current item and run (operation, step/total) and its
    pending items; and, as before rigs, ``worker``/``current``/``pending`` of the whole queue."""
    status_file = status_file or queue.path.with_name(queue.path.name + ".d") / "status.json"
    workers = [w for w in queue.workers() if _alive(w)]
    running = queue.running_attempts()
    pending = queue.items(("pending",))
    names = sorted({a["rig"] for a in running} | {i.rig for i in pending}
                   | {r for w in workers for r in (w["rigs"] or ())} - {None})
    by_rig = []
    for rig in names:
        serving = [w for w in workers if w["rigs"] is None or rig in w["rigs"]]
        cur = next((a for a in reversed(running) if a["rig"] == rig), None)
        current = None
        if cur is not None:
            current = {"item": cur["item_id"], "name": cur["name"], "attempt": cur["id"], "since": cur["started"],
                       "host": cur["host"]}
            w = next((w for w in serving if w["id"] == cur["worker_id"]), None)
            run = _published_run(w) if w else None
            if run:
                current["run"] = run
        shown = ("id", "host", "pid", "version", "since", "renewed", "live")
        by_rig.append({"rig": rig, "workers": [{k: w[k] for k in shown} for w in serving],
                       "current": current, "pending": [i.id for i in pending if i.rig == rig],
                       "paused": bool(queue.flag("paused") or queue.flag(f"paused:{rig}"))})
    legacy = next((w for w in workers if w["rigs"] is None), None)
    current = None
    if running:
        a = running[-1]
        current = {"item": a["item_id"], "name": a["name"], "attempt": a["id"], "since": a["started"], "rig": a["rig"]}
        run = _run_status(status_file)
        if run:
            current["run"] = run
    return {"worker": ({"pid": legacy["pid"], "since": legacy["since"], "host": legacy["host"]} if legacy else None),
            "paused": bool(queue.flag("paused")), "current": current, "pending": len(pending), "rigs": by_rig}
