"""CiA 402 (CANopen drives and motion control): the state machine's statusword table and
the controlword commands, shared by the driver (hardware.can_hand) and the emulated drives
(hardware.sim.drives)."""

from __future__ import annotations

__all__ = ["STATES", "STATE_BITS", "state_of", "read_homed"]

# the objects of the 402 profile the driver, the preflight and the emulated drive use
OD_CONTROLWORD, OD_STATUSWORD, OD_MODE, OD_MODE_DISPLAY = 0x6040, 0x6041, 0x6060, 0x6061

# controlword commands and bits
CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE = 0x00, 0x02, 0x06, 0x07, 0x0F
CW_NEW_SETPOINT, CW_CHANGE_IMMEDIATELY, CW_FAULT_RESET = 0x10, 0x20, 0x80

# statusword bits
SW_READY, SW_SWITCHED_ON, SW_OP_ENABLED, SW_FAULT = 0x0001, 0x0002, 0x0004, 0x0008
SW_VOLTAGE, SW_QUICK_STOP, SW_SWITCH_ON_DISABLED, SW_WARNING = 0x0010, 0x0020, 0x0040, 0x0080
SW_REMOTE, SW_TARGET_REACHED, SW_SETPOINT_ACK, SW_FOLLOWING_ERROR = 0x0200, 0x0400, 0x1000, 0x2000
# in homing mode (6) bits 12 and 13 mean: homing attained, homing error
SW_HOMING_ATTAINED, SW_HOMING_ERROR = 0x1000, 0x2000
MODE_PROFILE_POSITION, MODE_HOMING = 1, 6
#: homing methods the driver and the emulated drive know: 35 and 37 "the current position is
#: home"; 19 a home switch on the positive side, 21 on the negative side (home at its edge)
HOMING_METHODS = (19, 21, 35, 37)

#: state → (mask, value) of statusword bits 0..6 (CiA 402 table)
STATES = {"NOT READY TO SWITCH ON": (0x4F, 0x00), "SWITCH ON DISABLED": (0x4F, 0x40),
          "READY TO SWITCH ON": (0x6F, 0x21), "SWITCHED ON": (0x6F, 0x23),
          "OPERATION ENABLED": (0x6F, 0x27), "QUICK STOP ACTIVE": (0x6F, 0x07),
          "FAULT REACTION ACTIVE": (0x4F, 0x0F), "FAULT": (0x4F, 0x08)}

#: state → its statusword bits 0..6 (what a drive reports)
STATE_BITS = {name: value for name, (_, value) in STATES.items()}


def state_of(sw: int) -> str:
    """The CiA 402 state a statusword reports."""
    for name, (mask, value) in STATES.items():
        if sw & mask == value:
            return name
    return f"unknown (0x{sw:04X})"


def read_homed(set_mode, read_statusword) -> bool:
    """Whether a drive reports homing attained — the one reading of "homed" (the driver's and
    ``lmee rig check``'s). Statusword bit 12 means it in homing mode (6) only, so: mode 6, read
    the statusword, back to profile position (also when the read fails). ``set_mode(mode)``
    and ``read_statusword()`` are the caller's SDO access."""
    set_mode(MODE_HOMING)
    try:
        return bool(read_statusword() & SW_HOMING_ATTAINED)
    finally:
        set_mode(MODE_PROFILE_POSITION)
