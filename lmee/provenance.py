"""Where data came from, in the one wording every output uses."""

from __future__ import annotations

__all__ = ["SIMULATED_RIG", "SIMULATED_RIG_SHORT", "provenance_line", "utc_iso", "simulated_rig_line"]


def utc_iso(t: float | None = None) -> str:
    """``2026-12-16T12:00:00Z``: a time (seconds since the epoch, default now) as the files
    lmee writes state it (run records, calibration files)."""
    import time
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))

#: what the simulated rig is, for reports, run-file metadata and logs (the brief: "say so plainly")
SIMULATED_RIG = ("SIMULATED rig: CANopen CiA 402 stepper drives emulated on a python-can virtual bus (or, as "
                 "sim-lab, in their own process behind an emulated slcan USB-CAN adapter), twin "
                 "physics (virtual-spring fingertips, sticking contact patches, gear backlash; not the LMEE solver "
                 "it is compared with) and a rendered camera (sim-lab: served as an MJPEG stream read through OpenCV); not a physical hand. Everything downstream of the "
                 "bus and the camera is the code a lab runs on its own hand.")

_DRIVES = {"virtual": "CiA 402 drives emulated on a python-can virtual bus in this process",
           "slcan": "CiA 402 drives emulated in a process of their own behind an emulated slcan USB-CAN adapter "
                    "(a pty), read by python-can's slcan backend"}
_CAMERA = {"sim": "a rendered camera handed over in process",
           "mjpeg": "a rendered camera served as an MJPEG stream on 127.0.0.1, read by lmee's mjpeg backend",
           "opencv": "a rendered camera served as an MJPEG stream on 127.0.0.1, read through OpenCV"}


def simulated_rig_line(name: str, can_interface: str, camera_backend: str) -> str:
    """The SIMULATED banner of one rig, in one line: the transports it actually uses (``sim``
    is no stream read through OpenCV; ``sim-lab`` reads MJPEG with lmee's own backend)."""
    drives = _DRIVES.get(can_interface, f"CiA 402 drives emulated behind can.interface {can_interface}")
    camera = _CAMERA.get(camera_backend, f"a rendered camera read by the {camera_backend} backend")
    return (f"SIMULATED rig {name}: {drives}; twin physics, not the LMEE solver it is compared with; {camera}. Not a "
            "physical hand; everything downstream of the bus and the camera is the code a lab runs.")


#: the same, in one line for footers and tables
SIMULATED_RIG_SHORT = "SIMULATED rig (emulated CiA 402 drives, twin physics, rendered camera; not a physical hand)"


def _archive_rigs(kinds: dict) -> str:
    """What recorded an archive reanalysis's runs, from their count per rig kind."""
    names = {"sim": SIMULATED_RIG_SHORT, "lab": "lab rig (physical hand)"}
    if len(kinds) == 1:
        kind = next(iter(kinds))
        if kind in names:
            return f"archived runs of a {names[kind]}"
    if not kinds:
        return "archived runs (see each run's rig metadata)"
    parts = ", ".join(f"{n} of a {names.get(k, 'rig not said in the file')}" for k, n in kinds.items())
    return f"archived runs: {parts}"


def provenance_line(prov: dict) -> str:
    """One line saying where data came from, for every output."""
    rig = prov.get("rig", "?")
    if prov.get("simulated"):
        rig = SIMULATED_RIG_SHORT
    elif rig == "lab":
        rig = "lab rig (physical hand)"
    elif rig == "archive":
        rig = _archive_rigs(prov.get("archive_rigs") or {})
    code = f" (code {prov['lmee_code']})" if prov.get("lmee_code") else ""
    config = f" | config {prov['config_hash']}" if prov.get("config_hash") else ""
    return f"data: {rig}{config} | lmee {prov.get('lmee_version', '?')}{code}"
