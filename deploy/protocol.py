"""Host side of the EverydayArm serial protocol (firmware/README.md): framing, messages, and
`ArmLink`, a client over pyserial with sequence numbers, timeouts, retries and a boot handshake.

A frame is COBS(type u8, seq u8, payload, crc u16 little-endian) followed by 0x00; the CRC is
CRC-16/CCITT-FALSE (`binascii.crc_hqx(data, 0xFFFF)`) over type + seq + payload.  Requests are
acknowledged with type 0x80 | request, the same seq, and a status byte first.

This module speaks bytes and pulse widths in microseconds only: it must not know joint angles,
calibration or kinematics (the arm driver in deploy/ does, on top of it), and it imports nothing
from evla_jax.
"""

from __future__ import annotations

import binascii
import enum
import contextlib
import struct
import time
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

PROTOCOL_VERSION = 1
N_CHANNELS = 7  # 6 joints + gripper, PCA9685 channels 0..6
TICK_MS, HOLD_MS, RELAX_MS = 20, 200, 2000
HARD_MIN_US, HARD_MAX_US = 400, 2700
MAX_FRAME = 64  # encoded bytes the firmware accepts in one frame
ACK = 0x80


class Msg(enum.IntEnum):
    SET_TARGETS = 0x01
    PING = 0x02
    RELAX = 0x03
    STATUS = 0x04
    SET_LIMITS = 0x05
    SET_OSC = 0x06
    BOOT = 0xFF  # arm -> host, unsolicited after every reset


class Status(enum.IntEnum):
    OK = 0
    CRC_ERROR = 1
    BAD_LENGTH = 2
    UNKNOWN_TYPE = 3
    CLAMPED = 4
    BAD_VALUE = 5


class Mode(enum.IntEnum):
    RELAXED = 0
    ACTIVE = 1
    HOLDING = 2


class FrameError(ValueError):
    """Bytes between two delimiters that are not a valid frame."""


def _name(type_: int) -> str:
    t = type_ & 0x7F if type_ != Msg.BOOT else type_
    return Msg(t).name if t in Msg._value2member_map_ else f"type {type_:#04x}"


class ArmLinkError(RuntimeError):
    """The arm did not answer as the protocol says."""


class ArmTimeout(ArmLinkError):
    pass


class ArmNak(ArmLinkError):
    """The arm refused a request (bad length, unknown type, bad value)."""

    def __init__(self, ack: "Ack"):
        super().__init__(f"arm refused {_name(ack.type)} seq {ack.seq}: {ack.status.name}")
        self.ack = ack


class ArmRebooted(ArmLinkError):
    """A BOOT frame arrived: the arm reset, its limits are defaults again and its outputs are off."""


def crc16(data: bytes) -> int:
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_encode(data: bytes) -> bytes:
    out, block = bytearray(), bytearray()
    for i, b in enumerate(data):
        if b == 0:
            out += bytes([len(block) + 1]) + block
            block.clear()
            continue
        block.append(b)
        if len(block) == 254 and i + 1 < len(data):
            out += b"\xff" + block
            block.clear()
    return bytes(out + bytes([len(block) + 1]) + block)


def cobs_decode(data: bytes) -> bytes:
    out, i = bytearray(), 0
    while i < len(data):
        code = data[i]
        end = i + code
        if code == 0 or end > len(data) or 0 in data[i + 1:end]:
            raise FrameError(f"malformed COBS at byte {i} of {data.hex()}")
        out += data[i + 1:end]
        i = end
        if code != 0xFF and i < len(data):
            out.append(0)
    return bytes(out)


@dataclass(frozen=True)
class Frame:
    type: int
    seq: int
    payload: bytes = b""


def encode_frame(type_: int, seq: int, payload: bytes = b"") -> bytes:
    """One frame on the wire, delimiter included."""
    if not (0 <= type_ <= 0xFF and 0 <= seq <= 0xFF):
        raise ValueError(f"type {type_} and seq {seq} must each fit a byte (0..255)")
    body = bytes([type_, seq]) + bytes(payload)
    return cobs_encode(body + struct.pack("<H", crc16(body))) + b"\x00"


def decode_frame(encoded: bytes) -> Frame:
    """Decode the bytes of one frame without its 0x00; raises FrameError."""
    raw = cobs_decode(encoded)
    if len(raw) < 4:
        raise FrameError(f"frame of {len(raw)} bytes is shorter than type + seq + crc")
    (crc,) = struct.unpack("<H", raw[-2:])
    if crc16(raw[:-2]) != crc:
        raise FrameError(f"CRC {crc:#06x} != computed {crc16(raw[:-2]):#06x} for {raw.hex()}")
    return Frame(raw[0], raw[1], raw[2:-2])


class FrameDecoder:
    """Splits a byte stream at 0x00 into frames; bad frames are counted and skipped."""

    def __init__(self, max_len: int = 256):
        self.max_len, self.errors = max_len, 0
        self._buf = bytearray()
        self._overflow = False

    def feed(self, data: bytes) -> list[Frame]:
        frames = []
        for b in data:
            if b != 0:
                if len(self._buf) < self.max_len:
                    self._buf.append(b)
                else:
                    self._overflow = True
                continue
            if self._overflow:
                self.errors += 1
            elif self._buf:
                try:
                    frames.append(decode_frame(bytes(self._buf)))
                except FrameError:
                    self.errors += 1
            self._buf.clear()
            self._overflow = False
        return frames


@dataclass(frozen=True)
class ChannelLimit:
    min_us: int
    max_us: int
    slew_us: int  # largest change of the pulse in one 20 ms tick


@dataclass(frozen=True)
class Ack:
    type: int
    seq: int
    status: Status
    data: bytes  # the payload after the status byte


@dataclass(frozen=True)
class PingInfo:
    version: int
    channels: int
    tick_ms: int
    hold_ms: int
    relax_ms: int


@dataclass(frozen=True)
class ArmStatus:
    mode: Mode
    energized_mask: int
    flags: int  # bit 0 last PCA9685 write ok, bit 1 an I2C timeout happened since boot
    uptime_ms: int
    since_valid_ms: int  # gap between this request and the valid frame before it; saturates at 65535
    rx_frames: int
    crc_errors: int
    dropped: int
    i2c_errors: int
    tx_overflows: int
    outputs_us: tuple[int, ...]  # 0 = off
    reset_cause: int  # MCUSR at boot (0 under Optiboot, which clears it)


def pack_targets(pulses_us: Sequence[int]) -> bytes:
    if len(pulses_us) != N_CHANNELS:
        raise ValueError(f"need {N_CHANNELS} pulse widths (6 joints + gripper), got {len(pulses_us)}")
    for v in pulses_us:
        if int(v) != v or not 0 <= v <= 0xFFFF:
            raise ValueError(f"pulse width {v!r} must be an integer number of us in 0..65535 (0 = off)")
    return struct.pack(f"<{N_CHANNELS}H", *(int(v) for v in pulses_us))


def pack_limits(limits: Sequence[ChannelLimit]) -> bytes:
    if len(limits) != N_CHANNELS:
        raise ValueError(f"need {N_CHANNELS} ChannelLimit entries, got {len(limits)}")
    out = b""
    for ch, lim in enumerate(limits):
        if not (HARD_MIN_US <= lim.min_us <= lim.max_us <= HARD_MAX_US and 1 <= lim.slew_us <= 0xFFFF):
            raise ValueError(f"channel {ch}: {lim} needs {HARD_MIN_US} <= min_us <= max_us <= "
                             f"{HARD_MAX_US} and slew_us >= 1")
        out += struct.pack("<3H", lim.min_us, lim.max_us, lim.slew_us)
    return out


def parse_status(data: bytes) -> ArmStatus:
    if len(data) != 34:
        raise ArmLinkError(f"STATUS reply carries {len(data)} bytes after the status, expected 34")
    mode, mask, flags, up, age, *counters = struct.unpack_from("<BBBIH5H", data)
    outputs = struct.unpack_from(f"<{N_CHANNELS}H", data, 19)
    if mode not in Mode._value2member_map_:
        raise ArmLinkError(f"STATUS reply reports mode {mode}, not one of {[m.value for m in Mode]}: "
                           "flash firmware that matches this host")
    return ArmStatus(Mode(mode), mask, flags, up, age, *counters, outputs, data[33])


def _reply_data(ack: Ack, n: int) -> bytes:
    """The ack's data after the status byte, checked to hold at least `n` bytes."""
    if len(ack.data) < n:
        raise ArmLinkError(f"{_name(ack.type)} ack seq {ack.seq} carries {len(ack.data)} bytes after "
                           f"the status, expected {n}: flash firmware that matches this host")
    return ack.data


class SerialLike(Protocol):
    def read(self, size: int = 1) -> bytes: ...

    def write(self, data: bytes) -> int | None: ...


class ArmLink:
    """Request/acknowledge client for the EverydayArm firmware over any pyserial-like port.

    Every request gets the next sequence number; its acknowledgement is awaited for `timeout`
    seconds and the request is re-sent (after a lone 0x00 that flushes any partial frame) up to
    `retries` times, also when the arm reports a CRC error.  Acknowledgements with another seq
    (late answers to earlier tries) are skipped.  A BOOT frame seen at any time raises ArmRebooted.
    """

    def __init__(self, port: SerialLike, timeout: float = 0.1, retries: int = 3,
                 clock: Callable[[], float] = time.monotonic):
        if timeout <= 0 or retries < 0:
            raise ValueError(f"timeout {timeout} must be > 0 s and retries {retries} >= 0")
        self.port, self.timeout, self.retries, self.clock = port, timeout, retries, clock
        self._decoder = FrameDecoder()
        self._pending: list[Frame] = []
        self._seq = 0
        self.boots = 0
        self.resends = 0

    @classmethod
    def open(cls, device: str, baudrate: int = 115200, **kw) -> "ArmLink":
        """Open a serial device (or any pyserial URL such as "loop://"); kw go to ArmLink()."""
        import serial  # pyserial, imported here so the framing code needs no port

        return cls(serial.serial_for_url(device, baudrate, timeout=0.005, write_timeout=1.0), **kw)

    def close(self) -> None:
        getattr(self.port, "close", lambda: None)()

    # -- bytes -------------------------------------------------------------------------------
    def _poll(self) -> None:
        waiting = getattr(self.port, "in_waiting", 0) or 1
        data = self.port.read(waiting)
        if data:
            self._pending += self._decoder.feed(data)

    def _next_frame(self, deadline: float) -> Frame | None:
        while not self._pending:
            if self.clock() >= deadline:
                return None
            self._poll()
        return self._pending.pop(0)

    # -- handshake ---------------------------------------------------------------------------
    def connect(self, boot_timeout: float = 3.0, expect_reset: bool = True) -> PingInfo:
        """Wait for the BOOT frame an Uno sends after the port opened (and reset it), then ping.

        Nothing is sent before BOOT while `expect_reset`: bytes sent into the bootloader's window
        are read as programmer commands.  If no BOOT comes in `boot_timeout` (a board that does
        not reset on open), it pings anyway.  Raises ArmLinkError on a protocol version mismatch.
        """
        deadline = self.clock() + boot_timeout
        while expect_reset:
            frame = self._next_frame(deadline)
            if frame is None or frame.type == Msg.BOOT:
                if frame is not None:
                    self.boots += 1
                    if frame.payload[:1] != bytes([PROTOCOL_VERSION]):
                        raise ArmLinkError(f"arm speaks protocol {frame.payload[:1].hex()}, "
                                           f"this host {PROTOCOL_VERSION}: flash matching firmware")
                break
        self.port.write(b"\x00")
        info = self.ping()
        if info.version != PROTOCOL_VERSION or info.channels != N_CHANNELS:
            raise ArmLinkError(f"arm reports protocol {info.version} with {info.channels} channels, "
                               f"expected {PROTOCOL_VERSION} with {N_CHANNELS}: flash matching firmware")
        return info

    # -- requests ----------------------------------------------------------------------------
    def request(self, type_: int, payload: bytes = b"") -> Ack:
        self._seq = (self._seq + 1) & 0xFF
        seq, frame = self._seq, encode_frame(type_, self._seq, payload)
        for attempt in range(self.retries + 1):
            if attempt:
                self.resends += 1
                self.port.write(b"\x00")
            self.port.write(frame)
            deadline = self.clock() + self.timeout
            while (reply := self._next_frame(deadline)) is not None:
                if reply.type == Msg.BOOT:
                    self.boots += 1
                    raise ArmRebooted(f"arm reset while waiting for seq {seq}: outputs off, "
                                      "limits back to defaults; send them again")
                if reply.type != (ACK | type_) or reply.seq != seq or not reply.payload:
                    continue
                if reply.payload[0] not in Status._value2member_map_:
                    raise ArmLinkError(f"{_name(reply.type)} ack seq {seq} has unknown status byte "
                                       f"{reply.payload[0]:#04x} (known: {[s.value for s in Status]}): "
                                       "flash firmware that matches this host")
                ack = Ack(reply.type, seq, Status(reply.payload[0]), reply.payload[1:])
                if ack.status == Status.CRC_ERROR:
                    break  # corrupted on the way: send it again
                if ack.status not in (Status.OK, Status.CLAMPED):
                    raise ArmNak(ack)
                return ack
        raise ArmTimeout(f"no acknowledgement for {_name(type_)} seq {seq} after "
                         f"{self.retries + 1} tries of {self.timeout} s")

    def ping(self) -> PingInfo:
        d = _reply_data(self.request(Msg.PING), 7)
        return PingInfo(d[0], d[1], d[2], *struct.unpack_from("<HH", d, 3))

    def set_targets(self, pulses_us: Sequence[int]) -> int:
        """Send 7 pulse widths (us, 0 = off); returns the mask of channels the arm clamped."""
        return _reply_data(self.request(Msg.SET_TARGETS, pack_targets(pulses_us)), 1)[0]

    def set_limits(self, limits: Sequence[ChannelLimit]) -> int:
        """Set per-channel min/max/slew; returns the mask of current targets that got clamped."""
        return _reply_data(self.request(Msg.SET_LIMITS, pack_limits(limits)), 1)[0]

    def relax(self, mask: int | None = None) -> None:
        """Turn channels off at once (all when mask is None)."""
        if mask is not None and not 0 <= mask < (1 << N_CHANNELS):
            raise ValueError(f"relax mask {mask:#x} must be a {N_CHANNELS}-bit channel mask")
        self.request(Msg.RELAX, b"" if mask is None else bytes([mask]))

    def status(self) -> ArmStatus:
        return parse_status(self.request(Msg.STATUS).data)

    def set_oscillator(self, osc_hz: int) -> int:
        """Calibrate the PCA9685 oscillator frequency (20-30 MHz); returns the new prescale."""
        if not 20_000_000 <= osc_hz <= 30_000_000:
            raise ValueError(f"oscillator {osc_hz} Hz outside 20-30 MHz: measure it "
                             "(real ones run 23-27 MHz)")
        return _reply_data(self.request(Msg.SET_OSC, struct.pack("<I", osc_hz)), 1)[0]


@contextlib.contextmanager
def open_arm_link(port: str, boot_timeout: float = 3.0, **kw):
    """An ArmLink on serial device `port` after the boot handshake; servos relaxed and the port
    closed on exit. kw go to ArmLink() (timeout, retries)."""
    link = ArmLink.open(port, **kw)
    try:
        link.connect(boot_timeout=boot_timeout)
        yield link
    finally:
        with contextlib.suppress(Exception):
            link.relax()
        link.close()
