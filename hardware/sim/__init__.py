"""The simulated rig: emulated CiA 402 drives, twin physics and a rendered camera.

``hardware.sim.emulated_drives(channel, node_ids, **settings)`` runs emulated drives on a
python-can virtual bus (see :mod:`hardware.sim.drives`).
"""

from __future__ import annotations


def __getattr__(name):
    if name in ("emulated_drives", "DriveEmulator", "EDS_PATH"):
        from hardware.sim import drives
        return getattr(drives, name)
    raise AttributeError(f"module 'hardware.sim' has no attribute {name!r}")


__all__ = ["emulated_drives", "DriveEmulator", "EDS_PATH"]
