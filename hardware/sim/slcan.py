"""An emulated USB–CAN adapter: the slcan (Lawicel) serial protocol on a pseudo-terminal.

A CANable or USBtin adapter appears to the host as a serial port speaking slcan: ASCII
commands ending in CR (``S8`` 1 Mbit/s, ``O`` open, ``C`` close, ``t1232AABB`` send a
standard frame, ``V`` version, ...), answered by CR (ok) or BEL (error), and received
frames written back as the same ``t``/``T``/``r``/``R`` lines. :class:`SlcanAdapter`
is that adapter's firmware on a pty: the host end is the pty's slave (``/dev/pts/N``),
opened by python-can's own ``slcan`` backend through pyserial exactly as a lab opens its
adapter; the bus end is a python-can virtual bus in this process, where the emulated
drives are.

The bus is one wire: a frame in either direction occupies it for its transmission time at
the bit rate (47 + 8·DLC bits for a standard data frame with its inter-frame space, 67 +
8·DLC extended; stuff bits not counted, so a lower bound), so frames take as long as on a
real 1 Mbit/s bus and queue behind each other.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import tty

import can

log = logging.getLogger(__name__)

__all__ = ["SlcanAdapter", "BITRATES", "frame_bits", "encode_frame", "parse_frame"]

#: slcan ``S<n>`` codes → bit/s
BITRATES = {"S0": 10_000, "S1": 20_000, "S2": 50_000, "S3": 100_000, "S4": 125_000, "S5": 250_000,
            "S6": 500_000, "S7": 750_000, "S8": 1_000_000}
_OK, _ERR = b"\r", b"\x07"


def frame_bits(dlc: int, extended: bool = False, remote: bool = False) -> int:
    """Bits a CAN 2.0 frame occupies the bus, with the 3-bit inter-frame space (no stuff bits)."""
    return (67 if extended else 47) + (0 if remote else 8 * int(dlc))


def encode_frame(msg: can.Message) -> bytes:
    """The slcan line (without CR) for a received frame."""
    if msg.is_extended_id:
        head = f"{'R' if msg.is_remote_frame else 'T'}{msg.arbitration_id:08X}{msg.dlc:d}"
    else:
        head = f"{'r' if msg.is_remote_frame else 't'}{msg.arbitration_id:03X}{msg.dlc:d}"
    return (head + ("" if msg.is_remote_frame else bytes(msg.data[:msg.dlc]).hex().upper())).encode()


def parse_frame(line: str) -> can.Message:
    """A ``t``/``T``/``r``/``R`` command → a frame; ValueError on a malformed one."""
    kind = line[:1]
    ext = kind in ("T", "R")
    n = 8 if ext else 3
    if kind not in ("t", "T", "r", "R") or len(line) < 1 + n + 1:
        raise ValueError(f"not a frame: {line!r}")
    can_id, dlc = int(line[1:1 + n], 16), int(line[1 + n], 16)
    if dlc > 8 or can_id >= (1 << (29 if ext else 11)):
        raise ValueError(f"bad id or length: {line!r}")
    remote = kind in ("r", "R")
    data = b"" if remote else bytes.fromhex(line[2 + n:2 + n + 2 * dlc])
    if len(data) != (0 if remote else dlc):
        raise ValueError(f"data shorter than its length code: {line!r}")
    return can.Message(arbitration_id=can_id, is_extended_id=ext, is_remote_frame=remote, dlc=dlc, data=data)


class SlcanAdapter:
    """The adapter on a fresh pty, bridging to the virtual bus ``channel`` (start / stop).

    ``path`` is the host's serial port. ``frames`` counts the frames it carried each way.
    """

    def __init__(self, channel: str, version: str = "V1013", serial: str = "NLMEE"):
        self.channel = channel
        self.version, self.serial = version, serial
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)            # as a USB CDC port: no echo, no line discipline
        self.path = os.ttyname(self._slave)
        self.bitrate = 1_000_000
        self.open = False
        self.listen_only = False
        self.frames = {"to_bus": 0, "to_host": 0}
        self.errors = 0
        self._bus = None
        self._wire = threading.Lock()      # one frame on the wire at a time
        self._free_at = 0.0
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # -- the wire
    def _occupy(self, msg: can.Message) -> None:
        """Hold the bus for ``msg``'s transmission time (after any frame already on it)."""
        with self._wire:
            now = time.perf_counter()
            start = max(now, self._free_at)
            self._free_at = start + frame_bits(msg.dlc, msg.is_extended_id, msg.is_remote_frame) / self.bitrate
            end = self._free_at
        while (left := end - time.perf_counter()) > 0:
            time.sleep(left if left > 2e-4 else 0)

    def _to_host(self, data: bytes) -> None:
        with self._write_lock:
            view = memoryview(data)
            while view:
                try:
                    n = os.write(self._master, view)
                except OSError:
                    return
                view = view[n:]

    # -- host → adapter
    def _command(self, line: str) -> bytes:
        c = line[:1]
        if c in ("t", "T", "r", "R"):
            if not self.open or self.listen_only:
                return _ERR
            try:
                msg = parse_frame(line)
            except ValueError:
                return _ERR
            self._occupy(msg)
            self._bus.send(msg)
            self.frames["to_bus"] += 1
            return (b"Z" if c in ("T", "R") else b"z") + _OK
        if c == "S" and line in BITRATES:
            if self.open:
                return _ERR
            self.bitrate = BITRATES[line]
            return _OK
        if c in ("O", "L"):
            if self.open:
                return _ERR
            self.open, self.listen_only = True, c == "L"
            return _OK
        if c == "C":
            self.open = False
            return _OK
        if c == "V":
            return self.version.encode() + _OK
        if c == "v":
            return b"vLMEE" + _OK
        if c == "N":
            return self.serial.encode() + _OK
        if c == "F":
            return b"F00" + _OK
        if line == "" or c in ("Z", "Y", "s", "X", "W", "M", "m"):   # timestamps, FD rate, BTR...: accepted
            return _OK
        return _ERR

    def _from_host(self) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                chunk = os.read(self._master, 4096)
            except OSError:                 # the pty is gone
                return
            if not chunk:
                return
            buf += chunk
            *lines, buf = buf.split(b"\r")
            for raw in lines:
                try:
                    reply = self._command(raw.decode("ascii").strip("\n"))
                except (UnicodeDecodeError, can.CanError):
                    reply = _ERR
                if reply == _ERR:
                    self.errors += 1
                self._to_host(reply)

    # -- bus → host
    def _from_bus(self) -> None:
        while not self._stop.is_set():
            msg = self._bus.recv(timeout=0.05)
            if msg is None or not self.open:
                continue
            self._occupy(msg)
            self._to_host(encode_frame(msg) + _OK)
            self.frames["to_host"] += 1

    def start(self) -> "SlcanAdapter":
        self._bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        for name, target in (("host", self._from_host), ("bus", self._from_bus)):
            t = threading.Thread(target=target, name=f"slcan-{name}-{self.path}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        for fd in (self._slave, self._master):
            try:
                os.close(fd)
            except OSError:
                pass
        for t in self._threads:
            t.join(timeout=2)
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
