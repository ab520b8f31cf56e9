"""Suspenders: checks the runner makes between basic motions (and on every frame), from the
rig config's ``suspenders`` section. While one trips the hand holds its position; the run
goes on from the same basic motion when all have been clear for ``resume_after_s``, and is
aborted after ``max_suspend_s``.

* ``interlock_file``: suspended while this file exists (a door switch's script touches it;
  looked at before every move); ``interlock_command``: suspended while this command exits
  non-zero (run at most every ``poll_s``).
* ``camera_dark_below`` / ``camera_saturated_above``: grey levels; a frame whose 99th
  percentile is below the first (lights off) or with more than 5 % of its pixels at the
  second or brighter (lid open) — :func:`lmee.vision.blob.exposure_problem`, the preflight's
  rule. A frame that trips is not recorded: the runner holds,
  probes the camera every ``poll_s`` and takes the frame again once it is clear.
* ``drive_warnings``: a drive reports a warning (an EMCY that is not a fault).
"""

from __future__ import annotations

import math
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from hardware.runner import Check


__all__ = ["SuspenderSettings", "build_checks"]


@dataclass(frozen=True)
class SuspenderSettings:
    poll_s: float = 0.5
    resume_after_s: float = 1.0
    max_suspend_s: float = 600.0
    interlock_file: str | None = None
    interlock_command: str | None = None
    camera_dark_below: float | None = None
    camera_saturated_above: float | None = None
    drive_warnings: bool = False

    def __post_init__(self):
        for k in ("poll_s", "resume_after_s", "max_suspend_s"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0 or not math.isfinite(v):
                raise ValueError(f"suspenders.{k} must be a number of seconds >= 0, got {v!r}")
        for k in ("camera_dark_below", "camera_saturated_above"):
            v = getattr(self, k)
            if v is not None and not (isinstance(v, (int, float)) and 0 <= v <= 255):
                raise ValueError(f"suspenders.{k} must be a grey level 0..255 or null, got {v!r}")

    @property
    def any(self) -> bool:
        return bool(self.interlock_file or self.interlock_command or self.camera_dark_below is not None
                    or self.camera_saturated_above is not None or self.drive_warnings)


class _Polled(Check):
    """A check whose answer is kept for ``poll_s`` (a command is not run before every move)."""

    def __init__(self, poll_s: float, clock=time.monotonic):
        self.poll_s, self.clock = poll_s, clock
        self._at, self._answer = -math.inf, None

    def refresh(self) -> None:
        """Forget the kept answer: the next call asks again."""
        self._at = -math.inf

    def __call__(self, state):
        now = self.clock()
        if now - self._at >= self.poll_s:
            self._answer, self._at = self.ask(state), now
        return self._answer


class Interlock(_Polled):
    """The file is looked at before every move (a stat: within one basic motion); the
    command is run at most every ``poll_s``."""

    def __init__(self, s: SuspenderSettings, clock=time.monotonic):
        super().__init__(s.poll_s, clock)
        self.file, self.command = s.interlock_file, s.interlock_command

    def __call__(self, state):
        if self.file and Path(self.file).exists():
            return f"interlock: {self.file} exists"
        return super().__call__(state) if self.command else None

    def ask(self, state):
        if self.command:
            try:
                p = subprocess.run(self.command, shell=True, stdin=subprocess.DEVNULL, capture_output=True,
                                   timeout=max(self.poll_s, 5.0))
            except subprocess.TimeoutExpired:
                return f"interlock: {self.command!r} did not answer"
            if p.returncode != 0:
                return f"interlock: {self.command!r} exited {p.returncode}"
        return None


class CameraLight(_Polled):
    """A frame too dark or too bright by :func:`lmee.vision.blob.exposure_problem` with the
    rig's ``camera_dark_below`` / ``camera_saturated_above`` (the preflight's rule)."""

    needs_camera = True

    def __init__(self, s: SuspenderSettings, clock=time.monotonic):
        super().__init__(s.poll_s, clock)
        self.dark, self.bright = s.camera_dark_below, s.camera_saturated_above

    def frame(self, img) -> str | None:
        if img is None:
            return None
        from lmee.vision.blob import exposure_problem

        problem, detail = exposure_problem(img, self.dark, self.bright)
        if problem == "dark":
            return f"camera dark: {detail}, 99 % below {self.dark:g} (lights off?)"
        if problem == "saturated":
            return f"camera saturated: {detail} (lid open?)"
        return None

    def ask(self, state):
        cam = getattr(state.rig, "camera", None) if state.rig is not None else None
        if cam is None:
            return None
        return self.frame(cam.probe())         # a look that is not recorded


class DriveWarnings(Check):
    def __call__(self, state):
        hand = getattr(state.rig, "hand", None) if state.rig is not None else None
        warnings = hand.warnings() if hand is not None and hasattr(hand, "warnings") else {}
        if warnings:
            return "drive warning: " + "; ".join(f"node {n}: {w}" for n, w in sorted(warnings.items()))
        return None


def build_checks(s: SuspenderSettings | None, clock=time.monotonic) -> list:
    """The checks the settings ask for (those with a ``frame`` method also judge each frame)."""
    if s is None:
        return []
    out: list = []
    if s.interlock_file or s.interlock_command:
        out.append(Interlock(s, clock))
    if s.camera_dark_below is not None or s.camera_saturated_above is not None:
        out.append(CameraLight(s, clock))
    if s.drive_warnings:
        out.append(DriveWarnings())
    return out
