"""The runner: the only code that moves the hand (DESIGN.md §8, the bluesky shape).

    plan (lmee.plan) ──► Runner.run(rig, plan, metadata) ──► hand, camera
                            │ between steps: checks (stop request, suspenders)
                            ▼ emits documents (lmee.documents: start, metadata, calibration_frame,
                              joint_command, joint_state, frame, event, message, settled, progress,
                              status, end)
                         subscribers: run-file recorder │ progress │ timers │ status │ live view

A subscriber is a callable ``subscriber(doc)``; ``kinds`` (optional) names the document
kinds it takes (:data:`lmee.documents.KINDS`), the others never reach it. How it is called:

* **queued** (the default): it has its own thread and a bounded queue (``queue_size``
  documents, default 256); the runner and the CAN receive thread only put documents in it, so
  a slow subscriber never delays a move or the heartbeat bookkeeping. One that falls behind
  loses its oldest documents; how many is logged and recorded (a ``subscriber_behind`` event)
  before the run's ``end``. At the end of a run the runner waits at most ``drain_s`` for the
  queue to empty.
* **synchronous** (``synchronous = True``, or ``critical = True``): called in the emitting
  thread, one document at a time unless it says ``thread_safe = True`` (then concurrently).
  For cheap bookkeeping (timers) and for the run-file recorder, which must lose nothing.

One marked ``critical = True`` (the recorder) that raises is a fault: the hand is stopped and
disabled and the run ends with that error. Any other subscriber that raises is logged and
dropped; the run goes on.

A check is a callable ``check(state) -> str | None`` asked before every move: None to go
on, a reason to hold. While any check holds, the hand holds its position (drives enabled,
no new target), a ``suspended`` event is emitted, and the runner asks again every
``hold_poll_s``; when all are clear the run goes on from the same basic motion
(``resumed``). Held longer than ``max_hold_s``: the run is aborted (:class:`RunAborted`).
:meth:`Runner.request_stop` (thread-safe) ends the run at the next step the same way.

A runner runs any number of plans, one at a time: the subscribers and checks given to
:meth:`Runner.run` (and its hold timings) are that run's, added to the runner's own.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

from lmee.documents import check_document, checking
from lmee.plan import Boundary, Home, Look, Move, Plan
from lmee.runfile.schema import LEVEL_ERROR, LEVEL_INFO, LEVEL_WARNING     # foxglove.Log's levels, declared once

log = logging.getLogger(__name__)

__all__ = ["Document", "HoldTimings", "Runner", "RunAborted", "RunState", "Subscriber", "SubscriberTraits", "traits",
           "Check", "RunFileRecorder", "ProgressSubscriber", "StatusSubscriber", "Timers"]

QUEUE_SIZE = 256          # a queued subscriber's documents in waiting
DRAIN_S = 2.0             # at a run's end, the longest wait for a queued subscriber to catch up


class RunAborted(RuntimeError):
    """The run was ended before its plan was done: a stop request or a hold too long."""


@dataclass(frozen=True)
class Document:
    """One thing that happened in a run: its kind and fields as :data:`lmee.documents.KINDS`
    declares them. ``t_ns``: when it happened (a frame's: its exposure start). ``seconds``:
    the time the runner spent producing it (the move, the grab, the settle)."""

    kind: str
    t_ns: int
    data: dict
    seconds: float = 0.0


@dataclass(frozen=True)
class HoldTimings:
    """How a run holds for its checks: poll every ``poll_s``, resume after ``resume_after_s``
    clear, abort after ``max_hold_s`` held (None: never)."""

    poll_s: float = 0.05
    max_hold_s: float | None = None
    resume_after_s: float = 0.0

    @classmethod
    def from_suspenders(cls, s) -> "HoldTimings":
        """A rig config's ``suspenders`` section (:class:`hardware.suspenders.SuspenderSettings`)."""
        if s is None:
            return cls()
        return cls(min(0.05, s.poll_s), s.max_suspend_s, s.resume_after_s)


class Check:
    """The check interface: ``check(state) -> str | None`` before every move (None: go on; a
    reason: hold). :meth:`refresh` (optional) is called while holding, before asking again
    (a check that keeps its answer for a while forgets it); :meth:`frame` (optional, None
    here) judges each recorded frame; :attr:`needs_camera`: only on a rig with a camera."""

    needs_camera: bool = False

    def __call__(self, state: "RunState") -> str | None:
        raise NotImplementedError

    def refresh(self) -> None:
        pass

    frame = None            # or a method frame(img) -> str | None: the checks that judge frames


class Subscriber:
    """The subscriber interface: ``subscriber(doc)``, and how the runner calls it, declared
    as class attributes (a plain function subscriber has the defaults). :func:`traits` reads
    them, once per subscriber."""

    #: the name in logs and events (default: the class's or function's name)
    name: str | None = None
    #: the document kinds it takes (None: every kind)
    kinds: frozenset | None = None
    #: a queued subscriber's queue (documents; the oldest lost when full)
    queue_size: int = QUEUE_SIZE
    #: it raising is a fault of the run (the recorder); implies synchronous
    critical: bool = False
    #: called in the emitting thread instead of its own (cheap bookkeeping)
    synchronous: bool = False
    #: a synchronous one that may be called from two threads at once (the recorder)
    thread_safe: bool = False

    def __call__(self, doc: "Document") -> None:
        raise NotImplementedError


@dataclass(frozen=True)
class SubscriberTraits:
    name: str
    kinds: frozenset | None
    queue_size: int
    critical: bool
    synchronous: bool
    thread_safe: bool


def traits(sub) -> SubscriberTraits:
    """How the runner calls ``sub``: its :class:`Subscriber` attributes, the defaults where a
    callable does not declare them (a function, a bound method)."""
    d = Subscriber
    name = getattr(sub, "name", None) or getattr(sub, "__name__", None) or type(sub).__name__
    critical = bool(getattr(sub, "critical", d.critical))
    return SubscriberTraits(name=str(name), kinds=getattr(sub, "kinds", d.kinds),
                            queue_size=int(getattr(sub, "queue_size", d.queue_size)), critical=critical,
                            synchronous=critical or bool(getattr(sub, "synchronous", d.synchronous)),
                            thread_safe=bool(getattr(sub, "thread_safe", d.thread_safe)))


class _Delivery:
    """A queued subscriber's thread and bounded queue (the oldest document lost when full)."""

    def __init__(self, sub, on_error: Callable):
        import collections

        self.sub, self.on_error = sub, on_error
        t = traits(sub)
        self.name = t.name
        self.q: collections.deque = collections.deque(maxlen=t.queue_size)
        self.cond = threading.Condition()
        self.lost = self.given = 0
        self.closing = self.failed = self.reported = False
        self.busy = False
        self.thread = threading.Thread(target=self._work, name=f"lmee-subscriber-{self.name}", daemon=True)
        self.thread.start()

    def put(self, doc: Document) -> None:
        with self.cond:
            if self.failed or self.closing:
                return
            if len(self.q) == self.q.maxlen:
                self.lost += 1
                if self.lost == 1:
                    log.warning("subscriber %s falls behind: its oldest documents are lost (queue of %d)",
                                self.name, self.q.maxlen)
            self.q.append(doc)
            self.given += 1
            self.cond.notify()

    def _work(self) -> None:
        while True:
            with self.cond:
                while not self.q and not self.closing:
                    self.cond.wait(0.5)
                if not self.q:
                    return
                doc = self.q.popleft()
                self.busy = True
            try:
                self.sub(doc)
            except Exception as exc:
                with self.cond:
                    self.failed, self.busy = True, False
                    self.q.clear()
                self.on_error(self.sub, doc, exc)
                return
            with self.cond:
                self.busy = False
                self.cond.notify_all()

    def drain(self, timeout: float) -> None:
        """Wait (at most ``timeout``) until every document given so far was handled."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while (self.q or self.busy) and not self.failed:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self.cond.wait(min(left, 0.1))

    def close(self, timeout: float) -> None:
        """Drain (at most ``timeout``), then stop: what is still queued is lost."""
        self.drain(timeout)
        with self.cond:
            self.closing = True
            self.lost += len(self.q)
            self.q.clear()
            self.cond.notify_all()
        self.thread.join(timeout=max(0.0, timeout))


@dataclass
class RunState:
    """What a check (and a status subscriber) sees of the run in progress."""

    step: int = 0                  # basic motions done
    total: int = 0
    op: int = 0
    cycle: int = 0
    frames: int = 0
    dropped: int = 0
    last_frame: Any = None         # the last camera frame (uint8 array) or None
    suspended: str | None = None   # why the hand holds, or None
    lost: dict = field(default_factory=dict)   # queued subscriber -> documents it lost (fell behind)
    homed: dict | None = None      # a homing plan: finger -> homed after it
    homed_before: dict | None = None   # ... and before it
    started_ns: int = 0
    rig: Any = None                # the rig being run (a check may read its hand or camera)


class _HandRecorder:
    """What the hand reports to (its fault events, every CAN frame), as documents."""

    def __init__(self, runner: "Runner"):
        self._runner = runner

    def log(self, topic: str, message: dict, t_ns: int | None = None) -> None:
        self._runner.emit("message", {"topic": topic, "message": message}, t_ns)

    def log_event(self, kind: str, message: str = "", t_ns: int | None = None, level: int = LEVEL_INFO,
                  **fields) -> None:
        self._runner.event(kind, message, t_ns, level, **fields)


class Runner:
    """Executes plans on a rig; see the module docstring."""

    def __init__(self, subscribers: Iterable[Callable] = (), checks: Iterable[Callable] = (),
                 hold_poll_s: float = 0.05, max_hold_s: float | None = None, resume_after_s: float = 0.0,
                 clock_ns=time.time_ns, sleep=time.sleep, drain_s: float = DRAIN_S):
        self.subscribers = list(subscribers)
        self.checks = list(checks)
        self.hold = HoldTimings(float(hold_poll_s), max_hold_s, float(resume_after_s))
        self.drain_s = float(drain_s)
        self._clock, self._sleep = clock_ns, sleep
        self._lock = threading.RLock()
        self._calling: dict[int, threading.RLock] = {}      # id(subscriber) -> its call lock
        self._traits_of: dict[int, tuple] = {}               # id(subscriber) -> (it, its traits)
        self._stop = threading.Event()
        self._stop_reason = ""
        self._signalled = ""            # stop_from_signal's reason (a plain attribute: no lock)
        self._critical_error: BaseException | None = None
        self._running = False
        self._subs: list = []                               # this run's subscribers (runner's + run's)
        self._checks: list = []
        self._deliveries: dict[int, _Delivery] = {}        # id(queued subscriber) -> its delivery
        self._timings = self.hold
        self.state = RunState()
        self.recorder = _HandRecorder(self)       # give this to open_rig / open_hand
        self._check_documents = checking()

    # -- documents
    def _traits(self, sub) -> SubscriberTraits:
        t = self._traits_of.get(id(sub))
        if t is None or t[0] is not sub:
            t = self._traits_of[id(sub)] = (sub, traits(sub))
        return t[1]

    def _synchronous(self, sub) -> bool:
        return self._traits(sub).synchronous

    def emit(self, kind: str, data: dict, t_ns: int | None = None, seconds: float = 0.0) -> None:
        doc = Document(kind, self._clock() if t_ns is None else int(t_ns), data, seconds)
        if self._check_documents:            # the test suite: every document held to its declaration
            check_document(kind, data, doc.t_ns)
        with self._lock:
            subs = list(self._subs) if self._running else list(self.subscribers)
            deliveries = dict(self._deliveries)
        for sub in subs:
            tr = self._traits(sub)
            if tr.kinds is not None and kind not in tr.kinds:
                continue                   # it takes other kinds only (a live view: no CAN frames)
            d = deliveries.get(id(sub))
            if d is not None:              # queued: its own thread takes it from here
                d.put(doc)
                continue
            # synchronous: one call at a time per subscriber (the main and the CAN receive thread
            # both emit), unless it says it is thread-safe (the recorder: its writer locks)
            calling = None if tr.thread_safe else self._calling.setdefault(id(sub),
                                                                                            threading.RLock())
            with calling or contextlib.nullcontext():
                with self._lock:
                    if sub not in (self._subs if self._running else self.subscribers):
                        continue           # dropped meanwhile
                self._call(sub, doc, kind)

    def _call(self, sub, doc: Document, kind: str) -> None:
        try:
            sub(doc)
        except Exception as exc:
            if self._traits(sub).critical:
                with self._lock:
                    if self._critical_error is None:
                        self._critical_error = exc
                if threading.current_thread() is threading.main_thread() or kind != "message":
                    raise
                log.error("recording failed on the bus thread: %s", exc)
            else:
                self._drop(sub, doc, exc)

    def _drop(self, sub, doc: Document, exc: BaseException) -> None:
        log.warning("subscriber %r failed on %s (%s); it is dropped, the run goes on", sub, doc.kind, exc)
        with self._lock:
            for group in (self._subs, self.subscribers):
                if sub in group:
                    group.remove(sub)

    def event(self, kind: str, message: str = "", t_ns: int | None = None, level: int = LEVEL_INFO,
              **fields) -> None:
        from lmee.runfile.writer import source_location

        file, line = source_location()          # the code that raised it, for foxglove.Log's file/line
        self.emit("event", {"kind": kind, "message": message, "level": int(level), "file": file, "line": line,
                            "fields": {k: v for k, v in fields.items() if v is not None}}, t_ns)

    def request_stop(self, reason: str = "stop requested") -> None:
        """End the run at the next step: the hand stopped and disabled, the run aborted. A
        request made between runs ends the next one at its first step."""
        self._stop_reason = reason
        self._stop.set()

    def stop_from_signal(self, reason: str) -> None:
        """:meth:`request_stop` for a signal handler: it sets one attribute and takes no lock
        (the handler runs in the main thread between two bytecodes, maybe inside a lock the
        runner holds); the process ends, so it is not cleared between runs."""
        self._signalled = reason

    def _stop_requested(self) -> str | None:
        """Why the run must end at this step (a stop request or a signal), or None."""
        if self._signalled:
            return self._signalled
        return self._stop_reason if self._stop.is_set() else None

    @contextlib.contextmanager
    def attached(self, *subscribers: Callable):
        """For the span of the ``with``: ``subscribers`` take what is emitted between runs as well
        as every run's documents — the CAN frames of the hand's bring-up before ``start`` and of
        its shutdown after ``end``, until the rig is closed (the run-file recorder, DESIGN.md §6:
        every CAN frame from the hand's open to its close). Between runs they are called in the
        emitting thread."""
        with self._lock:
            self.subscribers.extend(subscribers)
        try:
            yield self
        finally:
            with self._lock:
                self.subscribers[:] = [s for s in self.subscribers if all(s is not o for o in subscribers)]

    # -- execution
    def run(self, rig, plan: Plan, metadata: dict | None = None, subscribers: Iterable[Callable] = (),
            checks: Iterable[Callable] = (), hold: HoldTimings | None = None) -> RunState:
        """Execute ``plan`` on ``rig`` (see :func:`hardware.rig.open_rig`). ``metadata``: the
        run's records by name (``run``, ``hand``, ``calibration``, …), emitted as ``start``
        (the ``run`` record) and ``metadata`` documents; ``subscribers``, ``checks``, ``hold``:
        this run's, beside the runner's own. Any exception stops and disables the hand before
        it propagates."""
        records = {k: dict(v) for k, v in (metadata or {}).items()}
        with self._lock:
            if self._running:
                raise RuntimeError("this runner is running a plan already")
            self._running = True
            subs = [*self.subscribers, *subscribers]       # once each (an attached one may be given again)
            self._subs = [sub for i, sub in enumerate(subs) if all(sub is not o for o in subs[:i])]
            self._checks = [*self.checks, *checks]
            self._timings = hold or self.hold
            self._critical_error = None
            self._deliveries = {id(sub): _Delivery(sub, self._drop) for sub in self._subs
                                if not self._synchronous(sub)}
        st = self.state = RunState(total=plan.moves, started_ns=self._clock(), rig=rig)
        try:
            if plan.kind == "protocol":
                self._require_homed(rig)     # a refusal comes before `start`: nothing is recorded (the
            self.emit("start", records.get("run", {}))     # recorder begins its file there)
            for name, values in records.items():
                self.emit("metadata", {"name": name, "values": values})
            # the outcome is decided once, here: the plan done and no critical error (one the CAN
            # thread set after the last step included) is a success; anything else a failure,
            # the hand stopped and disabled first. Then exactly one `end`.
            try:
                self._run(rig, plan, st)
                self._raise_critical()
            except BaseException as exc:
                rig.hand.stop_and_disable()
                try:             # the hand is stopped and disabled; tell the subscribers how it ended
                    self._end(st, error=f"{type(exc).__name__}: {exc}")
                except Exception:
                    log.debug("a subscriber failed on the end of a failed run", exc_info=True)
                raise
            self._end(st)
        finally:
            for d in self._deliveries.values():      # after `end`: the rest of what they were given
                d.close(self.drain_s)
            with self._lock:
                self._running = False
                self._deliveries = {}
                self._stop.clear()
        return st

    def _end(self, st: RunState, error: str | None = None) -> None:
        """The queued subscribers catch up (at most ``drain_s``); any that lost documents is
        recorded; then ``end``."""
        for d in self._deliveries.values():
            d.drain(self.drain_s)
        for d in self._deliveries.values():
            if d.lost and not d.reported:
                d.reported = True
                st.lost[d.name] = d.lost
                self.event("subscriber_behind", f"subscriber {d.name} fell behind and lost {d.lost} of its "
                                                f"{d.given} documents (queue of {d.q.maxlen})",
                           level=LEVEL_WARNING, subscriber=d.name, lost=d.lost, documents=d.given)
        data = {"moves": st.step, "frames": st.frames, "dropped": st.dropped}
        if error is not None:
            data["error"] = error
        self.emit("end", data)

    def _run(self, rig, plan: Plan, st: RunState) -> None:
        self.emit("metadata", {"name": "rig", "values": rig.metadata()})
        self.event("run_start", plan.description)
        board = rig.camera.calibration_frame() if plan.kind == "protocol" and rig.camera is not None else None
        if board is not None:
            self.emit("calibration_frame", {"image": board})
            from lmee.vision.calibration import CalibrationError
            try:
                record = rig.calibration_record(board)      # the rig's board and lens model
            except CalibrationError as exc:                 # extraction falls back
                self.event("calibration_failed", str(exc), level=LEVEL_WARNING)
                log.warning("calibration failed: %s; extraction will fall back", exc)
            else:
                self.emit("metadata", {"name": "calibration", "values": record})
        rig.hand.enable()
        r0, l0 = rig.hand.read_joints()                 # the joints the first frame sees
        self.emit("joint_state", {"theta_r_deg": r0, "theta_l_deg": l0, "op": 0, "cycle": 0})
        for step in plan.steps:
            self._raise_critical()
            if isinstance(step, Move):
                self._hold(st)
                self.emit("joint_command", {"theta_r_deg": step.theta_r_deg, "theta_l_deg": step.theta_l_deg,
                                            "op": step.op, "cycle": step.cycle, "step": step.index})
                a = time.perf_counter()
                ar, al = rig.hand.move_to(step.theta_r_deg, step.theta_l_deg)
                moved = time.perf_counter() - a
                self.emit("joint_state", {"theta_r_deg": ar, "theta_l_deg": al, "op": step.op,
                                          "cycle": step.cycle}, seconds=moved)
                a = time.perf_counter()
                rig.settle()
                self.emit("settled", {}, seconds=time.perf_counter() - a)
                st.step, st.op, st.cycle = step.index + 1, step.op, step.cycle
                self.emit("progress", {"done": st.step, "total": st.total, "op": step.op, "cycle": step.cycle})
            elif isinstance(step, Look):
                self._look(rig, st)
            elif isinstance(step, Boundary):
                self.event(step.kind, f"operation {step.op}", op=step.op, cycle=step.cycle)
            elif isinstance(step, Home):
                self._home(rig, step)
        rig.hand.disable()
        self.event("run_end", f"{plan.moves} basic motions, {st.frames} frames, {st.dropped} dropped"
                   if plan.kind == "protocol" else "homing done")
        for name, values in rig.end_records().items():     # what the rig says of the run (sim: its bad frames)
            self.emit("metadata", {"name": name, "values": values})

    def _home(self, rig, step: Home) -> None:
        """Homing: the checks first (the hand holds, unmoving, while one holds), then the drives'
        homing, which a stop request ends at once (the wait asks for it); the result recorded."""
        self._hold(self.state)
        before = self.state.homed_before = rig.hand.homed()
        self.event("homing_start", f"method {step.method}", method=step.method,
                   homed_before=",".join(f for f, ok in before.items() if ok) or "none")

        def stopped():
            if (why := self._stop_requested()) is not None:
                raise RunAborted(why)
            return False

        a = time.perf_counter()
        r, l = rig.hand.home(should_stop=stopped)
        homed = rig.hand.homed()
        self.emit("joint_state", {"theta_r_deg": r, "theta_l_deg": l, "op": 0, "cycle": 0},
                  seconds=time.perf_counter() - a)
        ok = all(homed.values())
        self.event("homing_done", f"homed: right {r:+.3f} deg, left {l:+.3f} deg" if ok else
                   f"not homed: {', '.join(f for f, h in homed.items() if not h)}",
                   level=LEVEL_INFO if ok else LEVEL_ERROR, method=step.method, right_deg=r, left_deg=l,
                   homed=",".join(f for f, h in homed.items() if h) or "none")
        self.state.homed = homed

    @staticmethod
    def _require_homed(rig) -> None:
        """Refuse drives whose joint zero is unknown, unless their encoders are absolute."""
        from hardware.hand import NotHomed

        if rig.config.hand.absolute_encoders:
            return
        homed = rig.hand.homed()
        missing = [f for f, ok in homed.items() if not ok]
        if missing:
            raise NotHomed(None, f"the drives are not homed ({', '.join(missing)}): their joint zero is wherever "
                                 f"they were at power-up. Run `lmee rig home` with this rig config "
                                 f"({rig.config.source}) first, or set hand.absolute_encoders: true if their "
                                 "encoders keep their zero")

    def _look(self, rig, st: RunState) -> None:
        t = self._clock()                               # the exposure starts now
        a = time.perf_counter()
        img = rig.camera.grab()
        grabbed = time.perf_counter() - a
        # the checks that judge frames (Check.frame; a plain callable check does not)
        frame_checks = [c for c in self._checks if getattr(c, "frame", None) is not None]
        while img is not None and frame_checks:         # a frame a check refuses is not recorded
            why = next((w for w in (c.frame(img) for c in frame_checks) if w), None)
            if not why:
                break
            for c in frame_checks:
                if getattr(c, "refresh", None) is not None:
                    c.refresh()                         # ask the camera afresh while holding
            self._hold(st, why)
            t = self._clock()
            a = time.perf_counter()
            img = rig.camera.grab()
            grabbed = time.perf_counter() - a
        data = {"image": img, "truth": rig.truth()}
        if img is None:
            st.dropped += 1
            data["reason"] = rig.camera.drop_reason or "camera delivered no frame"
        else:
            st.frames += 1
            st.last_frame = img
            exposed = rig.camera.last_exposure_ns
            if exposed is not None:
                t = exposed                             # the frame's own exposure time stamp
        self.emit("frame", data, t, seconds=grabbed)

    def _raise_critical(self) -> None:
        err = self._critical_error
        if err is not None:
            raise err

    def _hold(self, st: RunState, tripped: str | None = None) -> None:
        """Between steps: the stop request and the checks; hold (no new target) while a check
        says so (or ``tripped``, a frame check's reason), until all have been clear for
        ``resume_after_s``."""
        timings = self._timings
        held_since = clear_since = None
        while True:
            if (why := self._stop_requested()) is not None:
                raise RunAborted(why)
            reasons = [tripped] if tripped else []
            tripped = None
            for check in self._checks:
                why = check(st)
                if why:
                    reasons.append(str(why))
            now = time.monotonic()
            if not reasons:
                if held_since is None:
                    break
                clear_since = clear_since if clear_since is not None else now
                if now - clear_since >= timings.resume_after_s:
                    break
            else:
                clear_since = None
                if held_since is None:
                    held_since = now
                    st.suspended = "; ".join(reasons)
                    self.event("suspended", st.suspended, level=LEVEL_WARNING, step=st.step)
                    log.warning("suspended: %s", st.suspended)
                    self.emit("status", {"suspended": st.suspended})
            if held_since is not None and timings.max_hold_s is not None and now - held_since > timings.max_hold_s:
                raise RunAborted(f"suspended for more than {timings.max_hold_s:g} s ({st.suspended})")
            self._sleep(timings.poll_s)
        if held_since is not None:
            self.event("resumed", f"after {time.monotonic() - held_since:.2f} s ({st.suspended})", step=st.step)
            st.suspended = None       # the next move is followed by the usual settle before any frame
            self.emit("status", {"suspended": None})





# ----------------------------------------------------------------------------- subscribers


class RunFileRecorder(Subscriber):
    """The run-file subscriber: every document into records of a
    :class:`lmee.runfile.RunWriter` (DESIGN.md §6) — ``start`` begins a deferred writer's
    file, ``metadata`` documents are its metadata records, ``end`` finishes it (with a
    ``run_failed`` event when the run failed; the writer then keeps the file as
    ``NAME.failed.mcap``). The file is finished by the writer's owner after the rig closed, so
    the CAN frames of the hand's shutdown are recorded too."""

    critical = True
    thread_safe = True          # RunWriter serialises its own records
    kinds = frozenset({"start", "metadata", "calibration_frame", "joint_command", "joint_state", "frame", "event",
                       "message", "end"})

    def __init__(self, writer):
        self.writer = writer

    def __call__(self, doc: Document) -> None:
        w, d = self.writer, doc.data
        if doc.kind == "start":
            w.begin()                # a deferred writer's file exists from here (the preflight passed)
        elif doc.kind == "message":
            w.log(d["topic"], d["message"], doc.t_ns)
        elif doc.kind in ("joint_command", "joint_state"):
            w.log(f"/hand/{doc.kind}", d, doc.t_ns)
        elif doc.kind == "frame":
            if d["image"] is None:
                w.log_event("frame_dropped", d.get("reason") or "camera delivered no frame", doc.t_ns,
                            level=LEVEL_WARNING)
            else:
                w.log_image(d["image"], doc.t_ns)
            if d.get("truth") is not None:
                w.log("/sim/truth", d["truth"], doc.t_ns)
        elif doc.kind == "event":
            w.log_event(d["kind"], d["message"], doc.t_ns, level=d["level"], file=d.get("file"), line=d.get("line"),
                        **d["fields"])
        elif doc.kind == "metadata":
            w.add_metadata(d["name"], d["values"])
        elif doc.kind == "calibration_frame":
            w.log_image(d["image"], doc.t_ns, topic="/camera/calibration_image")
        elif doc.kind == "end" and "error" in d:
            # how it failed, recorded here (the writer then finishes the file as NAME.failed.mcap
            # without a record of its own); the file stays open for the CAN frames of the hand's
            # shutdown until the writer's owner closes it
            w.log_event("run_failed", d["error"], doc.t_ns, level=LEVEL_ERROR)
            w.failure_recorded = True


class ProgressSubscriber(Subscriber):
    """Feeds ``progress(done, total, note)`` (e.g. :func:`lmee.progress.progress_printer`)."""

    kinds = frozenset({"progress"})

    def __init__(self, progress: Callable):
        self.progress = progress

    def __call__(self, doc: Document) -> None:
        if doc.kind == "progress":
            d = doc.data
            note = f"Op {d['op']}" + (f" cycle {d['cycle']}" if d["op"] in (3, 4) else "")
            self.progress(d["done"], d["total"], note)


class StatusSubscriber(Subscriber):
    """Writes what the run is doing to a JSON file (atomically, at most every ``every_s``):
    pid, run id, grasp angle, op, cycle, step/total, suspended and why, since when. The
    queue worker's ``lmee queue status`` reads it."""

    kinds = frozenset({"start", "progress", "status", "end"})

    def __init__(self, path, every_s: float = 0.25):
        from pathlib import Path
        self.path, self.every_s = Path(path), every_s
        self._last = 0.0
        self._doc: dict = {}

    def _write(self) -> None:
        import json
        import os
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}")
        tmp.write_text(json.dumps(self._doc))
        os.replace(tmp, self.path)
        self._last = time.monotonic()

    def __call__(self, doc: Document) -> None:
        import os
        d = self._doc
        if doc.kind == "start":
            self._doc = {"pid": os.getpid(), "run_id": doc.data.get("run_id"),
                         "grasp_angle_deg": doc.data.get("grasp_angle_deg"), "step": 0, "total": doc.data.get("steps"),
                         "op": 0, "cycle": 0, "suspended": None, "since": doc.t_ns / 1e9, "state": "running"}
            self._write()
        elif doc.kind == "progress":
            d.update(step=doc.data["done"], total=doc.data["total"], op=doc.data["op"], cycle=doc.data["cycle"])
            if time.monotonic() - self._last >= self.every_s:
                self._write()
        elif doc.kind == "status":
            d["suspended"] = doc.data.get("suspended")
            d["suspended_since"] = doc.t_ns / 1e9 if d["suspended"] else None
            self._write()
        elif doc.kind == "end":
            d["state"] = "failed: " + doc.data["error"] if "error" in doc.data else "done"
            self._write()


@dataclass
class Timers(Subscriber):
    """Where the run's time went: CAN (moves), camera (grabs), physics (settling, sim only)."""

    synchronous = True          # a sum: cheap, and complete when the run returns
    kinds = frozenset({"joint_state", "frame", "settled"})

    seconds: dict = field(default_factory=lambda: {"can": 0.0, "camera": 0.0, "physics": 0.0})

    def __call__(self, doc: Document) -> None:
        key = {"joint_state": "can", "frame": "camera", "settled": "physics"}.get(doc.kind)
        if key is not None:
            self.seconds[key] += doc.seconds
