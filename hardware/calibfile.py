"""Calibration as its own step: ``lmee rig calibrate`` records the checkerboard frame and the
camera calibration it gives to a calibration file; runs with ``camera.calibration_frame:
file`` embed the current one in their ``calibration`` metadata without asking anybody, and
refuse to start with one older than ``camera.calibration_max_age_h`` or made with another
camera (one line saying which).

The file (JSON, ``format: lmee-calibration``) holds when it was made, the rig, the camera's
identity (:func:`camera_identity`: backend, device, resolution, and on the simulated rig its
lens model), the board, the RMS and the calibration record that extraction reads
(:meth:`lmee.vision.calibration.Calibration.to_record`); the board frame is a PNG beside it.
A new calibration never overwrites the previous one: that is renamed with its time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import time
from pathlib import Path

from lmee.errors import InputError
from lmee.provenance import utc_iso

log = logging.getLogger(__name__)

__all__ = ["CalibrationFileError", "camera_identity", "calibration_path", "write_calibration",
           "read_calibration", "check_calibration", "calibration_for_run", "FORMAT"]

FORMAT = "lmee-calibration"


class CalibrationFileError(InputError):
    """No usable calibration file for a run (missing, stale, another camera, unreadable)."""


def camera_identity(rig_config) -> str:
    """What makes a calibration valid for a camera: backend, device and resolution, and on the
    simulated rig the rendered camera's model (its lens and pose)."""
    c = rig_config.camera
    ident = f"{c.backend}:{c.device}:{c.width_px}x{c.height_px}"
    if rig_config.kind == "sim":
        model = json.dumps(dataclasses.asdict(rig_config.sim.camera), sort_keys=True, default=str)
        ident += f":sim-camera-{hashlib.sha256(model.encode()).hexdigest()[:10]}"
    return ident


def calibration_path(rig_config) -> Path:
    """``camera.calibration_file``, else ``$LMEE_CALIBRATION_DIR`` (or
    ``$XDG_STATE_HOME/lmee/calibration``, ``~/.local/state/lmee/calibration``) / ``<rig>.json``,
    the rig by its name (:func:`hardware.rig.rig_name`: ``sim-lab.json``)."""
    from hardware.rig import rig_name

    if rig_config.camera.calibration_file:
        return Path(rig_config.camera.calibration_file).expanduser()
    base = os.environ.get("LMEE_CALIBRATION_DIR")
    if not base:
        state = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
        base = os.path.join(state, "lmee", "calibration")
    return Path(base) / f"{rig_name(rig_config)}.json"


def write_calibration(path: Path, rig_config, calibration, board_frame, now: float | None = None) -> Path:
    """Write the calibration file (the previous one kept as ``NAME.<time>.json``); returns its path."""
    import cv2

    now = time.time() if now is None else now
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(now))
    frame = path.with_name(f"{path.stem}.{stamp}.png")
    if not cv2.imwrite(str(frame), board_frame):
        raise InputError(f"{frame}: cannot write the board frame")
    doc = {"format": FORMAT, "version": 1, "created_utc": utc_iso(now),
           "created_unix": now, "rig_config": rig_config.source, "camera": camera_identity(rig_config),
           "board": dataclasses.asdict(rig_config.calibration), "rms_px": float(calibration.rms_px),
           "mm_per_px": float(calibration.mm_per_px), "frame": frame.name, "record": calibration.to_record()}
    if path.exists():
        try:
            old = read_calibration(path)
        except CalibrationFileError:
            old = {}
        keep = path.with_name(f"{path.stem}.{(old.get('created_utc') or 'previous').replace(':', '')}.json")
        os.replace(path, keep)
    tmp = path.with_name(f".{path.name}.writing")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)
    return path


def read_calibration(path: Path) -> dict:
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationFileError(f"{path}: no calibration file; record one with `lmee rig calibrate`") from None
    except (OSError, ValueError) as exc:
        raise CalibrationFileError(f"{path}: unreadable calibration file ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or "record" not in doc:
        raise CalibrationFileError(f"{path}: not an lmee calibration file")
    return doc


def check_calibration(doc: dict, camera: str, now: float, max_age_h: float | None) -> str | None:
    """Why the calibration ``doc`` may not be used for ``camera`` at ``now`` (None: it may)."""
    if doc.get("camera") != camera:
        return (f"was made with another camera ({doc.get('camera')}), this rig's is {camera}; "
                "record one with `lmee rig calibrate`")
    if max_age_h is not None:
        age_h = (now - float(doc.get("created_unix", 0))) / 3600.0
        if age_h > max_age_h:
            return (f"is {age_h:.1f} h old (made {doc.get('created_utc')}), older than camera.calibration_max_age_h "
                    f"= {max_age_h:g} h; record a fresh one with `lmee rig calibrate`")
    return None


def calibration_for_run(rig_config, now: float | None = None) -> dict:
    """The run's ``calibration`` metadata from the current calibration file, or
    :class:`CalibrationFileError` with the one line saying why not."""
    path = calibration_path(rig_config)
    doc = read_calibration(path)
    why = check_calibration(doc, camera_identity(rig_config), time.time() if now is None else now,
                            rig_config.camera.calibration_max_age_h)
    if why:
        raise CalibrationFileError(f"{path}: the calibration {why}")
    log.info("calibration: %s (made %s, RMS %.3f px, %.4f mm/px)", path, doc["created_utc"], float(doc["rms_px"]),
             float(doc["record"].get("mm_per_px", float("nan"))))
    return {**doc["record"], "file": str(path), "file_created_utc": doc["created_utc"], "camera": doc["camera"]}
