"""The serial protocol between the PC (host) and the robot: frames and messages.

    wire = encode(Command(w_left=1.0, w_right=1.2, flags=ENABLE), seq=7)
    dec = Decoder()
    for frame in dec.feed(chunk):           # bytes in any chunking
        frame.seq, frame.message            # a Command, Telemetry, ...
    dec.stats                                # what was dropped, and why

A frame on the wire is 0x00, COBS(header | payload | crc), 0x00. The header is protocol
version (u8), message type (u8), sequence number (u16); the payload is a fixed
little-endian layout per type, at most 48 bytes; the CRC is CRC-16/CCITT-FALSE over
header and payload, little-endian. `docs/protocol.md` is the full specification, with
byte layouts, units, rates and worked example frames (a test decodes them).

How the decoder behaves: it keeps at most 64 bytes of an unfinished frame; a longer run
without a 0x00 is dropped and counted (`oversize`), so memory is bounded whatever it is
fed. Between delimiters, a run that is not valid COBS, fails the CRC, carries another
protocol version, an unknown type or the wrong length for its type is dropped and
counted by reason; nothing raises. Frames are yielded in order.

This module imports neither MuJoCo nor the twin: a firmware author can read it alone.
"""

from __future__ import annotations

import binascii
import struct
import zlib
from dataclasses import astuple, dataclass, field, fields
from typing import ClassVar, NamedTuple

from cobs import cobs

PROTOCOL_VERSION = 1
HEADER = struct.Struct("<BBH")  # version, type, seq
CRC = struct.Struct("<H")
MAX_PAYLOAD = 48
#: the decoder drops any run between delimiters longer than this
MAX_ENCODED = 64
DELIMITER = b"\x00"

# COMMAND flags
ENABLE = 1 << 0  # drive the wheels at the setpoints; 0 means stop and disarm
ARM = 1 << 1  # arm (or re-arm after a watchdog trip); without it a disarmed robot stays so

# TELEMETRY status bits
STATUS_ARMED = 1 << 0
STATUS_WATCHDOG = 1 << 1  # latched: the watchdog stopped the wheels; cleared by ARM
STATUS_SAT_LEFT = 1 << 2  # left duty at its limit this tick
STATUS_SAT_RIGHT = 1 << 3
STATUS_COMMAND_REJECTED = 1 << 4  # a setpoint was out of range or not finite and was clamped/ignored

GAINS_OK = 0
GAINS_REJECTED = 1


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor
    (check value 0x29B1 for b"123456789"). binascii's crc_hqx is exactly this CRC."""
    return binascii.crc_hqx(data, 0xFFFF)


class ProtocolError(ValueError):
    """A message that cannot be encoded (a field out of its range)."""


@dataclass(frozen=True)
class Message:
    TYPE: ClassVar[int] = 0
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<")
    NAME: ClassVar[str] = ""

    def pack(self) -> bytes:
        try:
            return self.LAYOUT.pack(*astuple(self))
        except struct.error as e:
            raise ProtocolError(f"{self.NAME}: {e}") from None

    @classmethod
    def unpack(cls, payload: bytes) -> Message:
        return cls(*cls.LAYOUT.unpack(payload))


@dataclass(frozen=True)
class Hello(Message):
    """Host to robot: start a session. The robot answers with INFO."""

    TYPE: ClassVar[int] = 0x01
    NAME: ClassVar[str] = "HELLO"
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<II")
    layout_hash: int = 0  # the host's LAYOUT_HASH
    # the host's pick for this HELLO, which its INFO echoes: an INFO still on its way from
    # an earlier HELLO (a backlog in the pipe) is told apart from this one's answer
    nonce: int | None = 0


@dataclass(frozen=True)
class Info(Message):
    """Robot to host: who it is and what it runs."""

    TYPE: ClassVar[int] = 0x02
    NAME: ClassVar[str] = "INFO"
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<IBBHIHHHfffffI")
    layout_hash: int = 0  # the firmware's LAYOUT_HASH: first, so it reads in any version
    fw_major: int = 0
    fw_minor: int = 0
    fw_patch: int = 0
    encoder_cpr: int = 0  # counts per wheel revolution (after quadrature and gearbox)
    firmware_rate_hz: int = 0  # PID and encoder sampling rate
    telemetry_rate_hz: int = 0  # TELEMETRY frames per second
    watchdog_ms: int = 0  # no valid COMMAND for this long brakes and disarms
    kp: float = 0.0  # PID gains in force: duty per rad/s of error, per rad, per rad/s^2
    ki: float = 0.0
    kd: float = 0.0
    # what a host cannot otherwise know: the clamp of rule 4, and what duty 1 means in volts
    wheel_limit_rad_s: float = 0.0  # setpoints beyond +-this are clamped, rad/s at the wheel
    supply_voltage_v: float = 0.0  # the H-bridge supply: motor voltage = duty x this
    hello_nonce: int | None = 0  # the nonce of the HELLO this INFO answers


@dataclass(frozen=True)
class Command(Message):
    """Host to robot: wheel speed setpoints."""

    TYPE: ClassVar[int] = 0x10
    NAME: ClassVar[str] = "COMMAND"
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<ffB")
    w_left: float = 0.0  # rad/s at the wheel
    w_right: float = 0.0
    flags: int = 0  # ENABLE | ARM


@dataclass(frozen=True)
class SetGains(Message):
    """Host to robot: new wheel PID gains, without reflashing. Answered by GAINS_ACK."""

    TYPE: ClassVar[int] = 0x11
    NAME: ClassVar[str] = "SET_GAINS"
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<fff")
    kp: float = 0.0
    ki: float = 0.0
    kd: float = 0.0


@dataclass(frozen=True)
class Ping(Message):
    """Host to robot: echo this token back (round-trip latency)."""

    TYPE: ClassVar[int] = 0x12
    NAME: ClassVar[str] = "PING"
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<Q")
    token: int = 0  # the host's clock in us, say


@dataclass(frozen=True)
class Telemetry(Message):
    """Robot to host, every telemetry period."""

    TYPE: ClassVar[int] = 0x20
    NAME: ClassVar[str] = "TELEMETRY"
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<QiiffffHHHHHHH")
    robot_time_us: int = 0  # the robot's clock at the encoder sample
    counts_left: int = 0  # encoder counters, wrapping i32
    counts_right: int = 0
    w_left: float = 0.0  # measured wheel speed, rad/s (count difference over one firmware period)
    w_right: float = 0.0
    duty_left: float = 0.0  # -1..1
    duty_right: float = 0.0
    last_command_seq: int = 0  # sequence number of the last COMMAND applied
    status: int = 0  # STATUS_* bits
    crc_failures: int = 0  # frames the robot dropped, wrapping u16
    overruns: int = 0  # bytes lost to a full receive buffer or frames it could not send
    stale_commands: int = 0  # COMMANDs ignored for an old sequence number
    # firmware ticks run on the last applied COMMAND, this frame's own tick included (0
    # before a session's first COMMAND; held at 65535): the tick it was applied at, which
    # last_command_seq alone tells only to within a telemetry period. None: a session of
    # an earlier layout, which did not report it
    command_ticks: int | None = 0
    # ticks the COMMAND applied before that one ran until it was superseded (0: none, or
    # both came between the same two ticks): a late COMMAND and the next share a period
    previous_command_ticks: int | None = 0


@dataclass(frozen=True)
class GainsAck(Message):
    """Robot to host: the answer to SET_GAINS, with the gains now in force."""

    TYPE: ClassVar[int] = 0x21
    NAME: ClassVar[str] = "GAINS_ACK"
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<HBfff")
    acked_seq: int = 0
    result: int = GAINS_OK
    kp: float = 0.0
    ki: float = 0.0
    kd: float = 0.0


@dataclass(frozen=True)
class Pong(Message):
    """Robot to host: the PING's token, and the robot's clock when it answered."""

    TYPE: ClassVar[int] = 0x22
    NAME: ClassVar[str] = "PONG"
    LAYOUT: ClassVar[struct.Struct] = struct.Struct("<QQ")
    token: int = 0
    robot_time_us: int = 0


MESSAGES: dict[int, type[Message]] = {
    m.TYPE: m for m in (Hello, Info, Command, SetGains, Ping, Telemetry, GainsAck, Pong)
}


def layout_hash(cut: dict[int, int] | None = None) -> int:
    """CRC-32 of every message's name, type, struct format and field names: a robot and
    host built from different layouts see different hashes in HELLO and INFO. `cut` gives
    an earlier layout as today's with some messages shorter ({type: fields it had}), since
    fields are only ever appended."""
    cut = cut or {}
    parts = []
    for m in sorted(MESSAGES.values(), key=lambda m: m.TYPE):
        names = [f.name for f in fields(m)][:cut.get(m.TYPE)]
        fmt = m.LAYOUT.format[:1 + len(names)]  # one struct code a field, after the byte order
        parts.append(f"{m.NAME}:{m.TYPE:#04x}:{fmt}:{','.join(names)}")
    return zlib.crc32(f"v{PROTOCOL_VERSION};{';'.join(parts)}".encode())


LAYOUT_HASH = layout_hash()


class EarlierLayout(NamedTuple):
    """A layout this protocol had before this one: today's with some messages cut short."""

    cut: dict[int, int]  # message type -> how many of today's fields it had
    lacked: str  # what it lacked, for the one line a host says on meeting it

    def size(self, message: type[Message]) -> int:
        return struct.calcsize(message.LAYOUT.format[:1 + self.cut.get(message.TYPE, len(fields(message)))])


#: the layouts docs/protocol.md has had before this one, oldest first (its table, which a
#: test holds to this). A host meeting one on the link names it, so which side is the
#: older; a session recorded in one replays, its missing fields None (parse_body's layout).
EARLIER_LAYOUTS = {
    0x3CDE434A: EarlierLayout({0x01: 1, 0x02: 11, 0x20: 12},
                              "HELLO without a nonce, INFO without wheel_limit_rad_s, supply_voltage_v and "
                              "hello_nonce, TELEMETRY without command_ticks and previous_command_ticks"),
    0x98853A32: EarlierLayout({0x01: 1, 0x02: 13, 0x20: 12}, "HELLO without a nonce, INFO without hello_nonce, "
                              "TELEMETRY without command_ticks and previous_command_ticks"),
}

for _m in MESSAGES.values():
    assert _m.LAYOUT.size <= MAX_PAYLOAD, _m


def earlier_hello(seq: int) -> bytes:
    """A HELLO as every earlier layout had it (the hash alone, 4 bytes), on the wire: a
    robot of an earlier layout drops this layout's longer HELLO for its length and would
    stay silent, and answers this one with its INFO, so a host can name its layout."""
    body = HEADER.pack(PROTOCOL_VERSION, Hello.TYPE, seq) + struct.pack("<I", LAYOUT_HASH)
    return DELIMITER + cobs.encode(body + CRC.pack(crc16(body))) + DELIMITER


def frame_body(message: Message, seq: int, *, version: int = PROTOCOL_VERSION) -> bytes:
    """header | payload | crc, before COBS."""
    if not 0 <= seq <= 0xFFFF:
        raise ProtocolError(f"sequence number must be 0..65535, got {seq}")
    body = HEADER.pack(version, message.TYPE, seq) + message.pack()
    return body + CRC.pack(crc16(body))


def encode(message: Message, seq: int, *, version: int = PROTOCOL_VERSION) -> bytes:
    """The frame as sent: 0x00, COBS(header | payload | crc), 0x00."""
    return DELIMITER + cobs.encode(frame_body(message, seq, version=version)) + DELIMITER


@dataclass(frozen=True)
class Frame:
    version: int
    type: int
    seq: int
    message: Message
    body: bytes  # header | payload | crc, as received (what a session file keeps)


@dataclass
class DecoderStats:
    frames: int = 0
    bytes_in: int = 0
    bytes_dropped: int = 0  # bytes of every run that did not make a frame
    oversize: int = 0  # runs longer than MAX_ENCODED without a delimiter
    cobs_errors: int = 0
    crc_failures: int = 0
    version_mismatch: int = 0
    unknown_type: int = 0
    bad_length: int = 0
    resyncs: int = 0  # runs thrown away (for any reason above) before the next 0x00

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def parse_body(body: bytes, stats: DecoderStats | None = None, layout: int = LAYOUT_HASH) -> Frame | None:
    """A decoded frame body (header | payload | crc) into a Frame, or None (counted).
    `layout` reads a recorded frame of an earlier layout (EARLIER_LAYOUTS): its fields as
    they were, the ones appended since None."""
    s = stats if stats is not None else DecoderStats()
    if len(body) < HEADER.size + CRC.size:
        s.bad_length += 1
        return None
    if crc16(body[:-2]) != CRC.unpack_from(body, len(body) - 2)[0]:
        s.crc_failures += 1
        return None
    version, mtype, seq = HEADER.unpack_from(body)
    if version != PROTOCOL_VERSION:
        s.version_mismatch += 1
        return None
    cls = MESSAGES.get(mtype)
    if cls is None:
        s.unknown_type += 1
        return None
    payload = body[HEADER.size:-2]
    if cls is Hello and len(payload) >= 4:
        # answered at any length from the hash's 4 bytes (docs/protocol.md, How the protocol
        # grows): the nonce where there is one, 0 for an earlier layout's HELLO
        nonce = struct.unpack_from("<I", payload, 4)[0] if len(payload) >= 8 else 0
        return Frame(version, mtype, seq, Hello(struct.unpack_from("<I", payload)[0], nonce), bytes(body))
    if layout != LAYOUT_HASH:
        return _parse_earlier(body, payload, cls, seq, EARLIER_LAYOUTS[layout], s)
    if len(payload) != cls.LAYOUT.size:
        s.bad_length += 1
        return None
    return Frame(version, mtype, seq, cls.unpack(payload), bytes(body))


def _parse_earlier(body: bytes, payload: bytes, cls: type[Message], seq: int, layout: EarlierLayout,
                   s: DecoderStats) -> Frame | None:
    n = layout.cut.get(cls.TYPE, len(fields(cls)))
    if len(payload) != layout.size(cls):
        s.bad_length += 1
        return None
    values = struct.unpack(cls.LAYOUT.format[:1 + n], payload)
    return Frame(PROTOCOL_VERSION, cls.TYPE, seq, cls(*values, *(None,) * (len(fields(cls)) - n)), bytes(body))


@dataclass
class Decoder:
    """Bytes in, frames out; see the module docstring for what it drops."""

    stats: DecoderStats = field(default_factory=DecoderStats)
    _buf: bytearray = field(default_factory=bytearray)
    _discarding: bool = False  # inside an oversize run: skip to the next delimiter
    #: the version byte of the last frame dropped for its version, for a host to report
    last_version_seen: int | None = None
    #: (layout_hash, payload length) of the last INFO dropped for its length: a robot of
    #: another layout, whose hash is at INFO's fixed place whatever its length
    last_foreign_info: tuple[int, int] | None = None

    def feed(self, data: bytes) -> list[Frame]:
        s = self.stats
        s.bytes_in += len(data)
        out: list[Frame] = []
        start = 0
        n = len(data)
        while start < n:
            end = data.find(0, start)
            if end < 0:
                chunk = data[start:]
                if self._discarding:
                    s.bytes_dropped += len(chunk)
                elif len(self._buf) + len(chunk) > MAX_ENCODED:
                    s.bytes_dropped += len(self._buf) + len(chunk)
                    s.oversize += 1
                    s.resyncs += 1
                    self._buf.clear()
                    self._discarding = True  # until the next delimiter
                else:
                    self._buf += chunk
                break
            chunk = data[start:end]
            start = end + 1
            if self._discarding:
                s.bytes_dropped += len(chunk)
                self._discarding = False
                continue
            if len(self._buf) + len(chunk) > MAX_ENCODED:
                s.bytes_dropped += len(self._buf) + len(chunk)
                s.oversize += 1
                s.resyncs += 1
                self._buf.clear()
                continue
            run = bytes(self._buf) + chunk if self._buf else chunk
            self._buf.clear()
            if not run:
                continue  # the delimiter pair between frames
            frame = self._decode_run(run)
            if frame is None:
                s.bytes_dropped += len(run)
                s.resyncs += 1
            else:
                s.frames += 1
                out.append(frame)
        return out

    def _decode_run(self, run: bytes) -> Frame | None:
        try:
            body = cobs.decode(run)
        except cobs.DecodeError:
            self.stats.cobs_errors += 1
            return None
        before, short = self.stats.version_mismatch, self.stats.bad_length
        frame = parse_body(body, self.stats)
        if self.stats.version_mismatch != before:
            self.last_version_seen = body[0]
        elif self.stats.bad_length != short and len(body) >= HEADER.size + 4 + CRC.size \
                and body[1] == Info.TYPE:
            payload = body[HEADER.size:-CRC.size]
            self.last_foreign_info = (struct.unpack_from("<I", payload)[0], len(payload))
        return frame

    @property
    def buffered(self) -> int:
        return len(self._buf)


class SeqCounter:
    """Sequence numbers out (u16, wrapping) and gap counting in."""

    def __init__(self) -> None:
        self.next_out = 0
        self.last_in: int | None = None
        self.gaps = 0  # frames missing between consecutive received sequence numbers
        self.received = 0

    def take(self) -> int:
        s = self.next_out
        self.next_out = (s + 1) & 0xFFFF
        return s

    def saw(self, seq: int) -> int:
        """Record a received sequence number; returns how many were missed before it."""
        self.received += 1
        missed = 0
        if self.last_in is not None:
            missed = (seq - self.last_in - 1) & 0xFFFF
            if missed > 0x8000:  # older than the last one: a reordering, not a gap
                missed = 0
        self.gaps += missed
        self.last_in = seq
        return missed


def seq_newer(a: int, b: int | None) -> bool:
    """Is sequence number a newer than b (u16 serial-number arithmetic, RFC 1982)?"""
    if b is None:
        return True
    d = (a - b) & 0xFFFF
    return 0 < d < 0x8000
