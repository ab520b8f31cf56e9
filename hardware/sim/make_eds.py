"""Write ``cia402_stepper.eds``, the emulated drive's object dictionary (run once; committed).

    python -m hardware.sim.make_eds

The objects are those a CiA 402 stepper drive in Profile Position mode offers (CiA 301
communication objects, CiA 402 device profile objects), with the default PDO mapping:
RPDO1 = controlword + target position, TPDO1 = statusword + position actual value
(event-driven, event timer 20 ms), TPDO2 = mode display + velocity actual. Homing mode (6):
method 0x6098, speeds 0x6099, acceleration 0x609A, home offset 0x607C, the home switch on
digital input 0x60FD bit 2. The pre-defined error field 0x1003 lists active errors.
"""

from __future__ import annotations

from pathlib import Path

U8, U16, U32, I8, I16, I32, VSTR = 0x0005, 0x0006, 0x0007, 0x0002, 0x0003, 0x0004, 0x0009

VARS = [  # index, name, type, access, default, pdo-mappable
    (0x1000, "Device type", U32, "ro", "0x00420192", 0),      # CiA 402, stepper
    (0x1001, "Error register", U8, "ro", "0", 1),
    (0x1008, "Manufacturer device name", VSTR, "const", "LMEE emulated CiA 402 stepper", 0),
    (0x1014, "COB-ID EMCY", U32, "rw", "$NODEID+0x80", 0),
    (0x1017, "Producer heartbeat time", U16, "rw", "100", 0),
    (0x603F, "Error code", U16, "ro", "0", 1),
    (0x6040, "Controlword", U16, "rww", "0", 1),
    (0x6041, "Statusword", U16, "ro", "0", 1),
    (0x605A, "Quick stop option code", I16, "rw", "2", 0),
    (0x6060, "Modes of operation", I8, "rww", "0", 1),
    (0x6061, "Modes of operation display", I8, "ro", "0", 1),
    (0x6062, "Position demand value", I32, "ro", "0", 1),
    (0x6064, "Position actual value", I32, "ro", "0", 1),
    (0x6065, "Following error window", U32, "rw", "2000", 0),
    (0x606C, "Velocity actual value", I32, "ro", "0", 1),
    (0x607A, "Target position", I32, "rww", "0", 1),
    (0x6081, "Profile velocity", U32, "rww", "20000", 1),
    (0x6083, "Profile acceleration", U32, "rw", "200000", 0),
    (0x6084, "Profile deceleration", U32, "rw", "200000", 0),
    (0x6085, "Quick stop deceleration", U32, "rw", "1000000", 0),
    (0x6502, "Supported drive modes", U32, "ro", "0x00000021", 0),   # profile position, homing
    (0x607C, "Home offset", I32, "rw", "0", 0),
    (0x6098, "Homing method", I8, "rw", "37", 0),
    (0x609A, "Homing acceleration", U32, "rw", "200000", 0),
    (0x60FD, "Digital inputs", U32, "ro", "0", 1),
]


def _pdo_comm(index, name, cob, trans, event_ms):
    return (index, name, [
        ("Highest sub-index supported", U8, "ro", "5"),
        ("COB-ID", U32, "rw", cob),
        ("Transmission type", U8, "rw", str(trans)),
        ("Inhibit time", U16, "rw", "0"),
        ("Reserved", U8, "rw", "0"),
        ("Event timer", U16, "rw", str(event_ms)),
    ])


def _pdo_map(index, name, entries):
    subs = [("Number of mapped objects", U8, "rw", str(len(entries)))]
    subs += [(f"Mapped object {i + 1}", U32, "rw", e) for i, e in enumerate(entries)]
    subs += [(f"Mapped object {i + 1}", U32, "rw", "0") for i in range(len(entries), 4)]
    return (index, name, subs)


RECORDS = [
    (0x1018, "Identity object", [("Highest sub-index supported", U8, "ro", "4"),
                                 ("Vendor-ID", U32, "ro", "0x00000000"),
                                 ("Product code", U32, "ro", "0x00000402"),
                                 ("Revision number", U32, "ro", "0x00010000"),
                                 ("Serial number", U32, "ro", "0")]),
    _pdo_comm(0x1400, "RPDO1 communication parameter", "$NODEID+0x200", 255, 0),
    _pdo_comm(0x1401, "RPDO2 communication parameter", "$NODEID+0x80000300", 255, 0),
    _pdo_map(0x1600, "RPDO1 mapping parameter", ["0x60400010", "0x607A0020"]),
    _pdo_map(0x1601, "RPDO2 mapping parameter", ["0x60600008"]),
    _pdo_comm(0x1800, "TPDO1 communication parameter", "$NODEID+0x180", 255, 20),
    _pdo_comm(0x1801, "TPDO2 communication parameter", "$NODEID+0x280", 255, 100),
    _pdo_map(0x1A00, "TPDO1 mapping parameter", ["0x60410010", "0x60640020"]),
    _pdo_map(0x1A01, "TPDO2 mapping parameter", ["0x60610008", "0x606C0020"]),
    (0x1003, "Pre-defined error field", [("Number of errors", U8, "rw", "0"),
                                         *((f"Standard error field {k}", U32, "ro", "0") for k in range(1, 5))]),
    (0x6099, "Homing speeds", [("Highest sub-index supported", U8, "ro", "2"),
                               ("Speed during search for switch", U32, "rw", "20000"),
                               ("Speed during search for zero", U32, "rw", "2000")]),
    (0x607D, "Software position limit", [("Highest sub-index supported", U8, "ro", "2"),
                                         ("Min position limit", I32, "rw", "-2147483648"),
                                         ("Max position limit", I32, "rw", "2147483647")]),
]


def _var_lines(name, dtype, access, default, mappable):
    return [f"ParameterName={name}", "ObjectType=0x7", f"DataType=0x{dtype:04X}", f"AccessType={access}",
            f"DefaultValue={default}", f"PDOMapping={mappable}"]


def eds_text() -> str:
    lines = ["[FileInfo]", "FileName=cia402_stepper.eds", "FileVersion=1", "FileRevision=0",
             "EDSVersion=4.0", "Description=LMEE emulated CiA 402 stepper drive (Profile Position)",
             "CreatedBy=lmee", "", "[DeviceInfo]", "VendorName=LMEE", "ProductName=Emulated CiA 402 stepper",
             "BaudRate_125=1", "BaudRate_250=1", "BaudRate_500=1", "BaudRate_1000=1", "SimpleBootUpSlave=1",
             "Granularity=8", "NrOfRXPDO=2", "NrOfTXPDO=2", "LSS_Supported=0", "",
             "[DummyUsage]", "Dummy0001=0", "Dummy0002=1", "Dummy0003=1", "Dummy0004=1", "Dummy0005=1",
             "Dummy0006=1", "Dummy0007=1", ""]
    all_idx = sorted([v[0] for v in VARS] + [r[0] for r in RECORDS])
    mandatory = [i for i in all_idx if i in (0x1000, 0x1001, 0x1018)]
    optional = [i for i in all_idx if i not in mandatory]
    for title, idxs in (("MandatoryObjects", mandatory), ("OptionalObjects", optional)):
        lines += [f"[{title}]", f"SupportedObjects={len(idxs)}"]
        lines += [f"{k + 1}=0x{i:04X}" for k, i in enumerate(idxs)] + [""]
    lines += ["[ManufacturerObjects]", "SupportedObjects=0", ""]
    by_index = {v[0]: v for v in VARS}
    recs = {r[0]: r for r in RECORDS}
    for i in all_idx:
        if i in by_index:
            _, name, dtype, access, default, mappable = by_index[i]
            lines += [f"[{i:04X}]", *_var_lines(name, dtype, access, default, mappable), ""]
        else:
            _, name, subs = recs[i]
            lines += [f"[{i:04X}]", f"ParameterName={name}", "ObjectType=0x9", f"SubNumber={len(subs)}", ""]
            for s, (sname, dtype, access, default) in enumerate(subs):
                lines += [f"[{i:04X}sub{s}]", *_var_lines(sname, dtype, access, default, 0), ""]
    return "\n".join(lines)


if __name__ == "__main__":
    out = Path(__file__).resolve().parents[1] / "cia402_stepper.eds"
    out.write_text(eds_text())
    print(f"wrote {out}")
