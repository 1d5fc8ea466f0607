"""docs/protocol.md's rules, one check each, held against both robots: the C core and the Python emulator.

Each rule below quotes the document and drives a robot only through bytes in, firmware
ticks and bytes out, so the same check runs on:
- `c`: the C reference firmware (`twin.firmwares.c.CFirmware`), skipped without a compiler;
- `python`: `hil.robot.emulator.Emulator` with its MuJoCo plant, over its real pty, stepped one
  firmware tick at a time (the body of its run loop, so no wall clock is involved).
"""

from __future__ import annotations

import itertools
import math
import os
import re
import select
import struct
import tty

import pytest
from cobs import cobs
from helpers import needs_firmware

from hil import protocol

RATE_HZ = 200
EVERY = 2  # ticks per TELEMETRY: 100 Hz
DT = 1.0 / RATE_HZ


class CRobot:
    def __init__(self) -> None:
        from twin.core.config import model_config
        from twin.firmwares.c import CFirmware

        needs_firmware("c")
        self.fw = CFirmware(model_config(rate_hz=RATE_HZ), telemetry_rate_hz=RATE_HZ / EVERY)
        self._make = lambda: CFirmware(model_config(rate_hz=RATE_HZ), telemetry_rate_hz=RATE_HZ / EVERY)
        self.k = 0
        self.k_boot = 0  # the tick the board last booted at: its clock counts from there
        self._pending = bytearray()
        self._out = bytearray()

    def send(self, data: bytes) -> None:
        self._pending += data

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            t = (self.k - self.k_boot) * DT
            if self._pending:
                self.fw.receive(bytes(self._pending), now_s=t)
                self._pending.clear()
            self.fw.tick(10 * self.k, -10 * self.k, now_s=t)
            self._out += self.fw.transmit()
            self.k += 1

    def received(self) -> bytes:
        out, self._out = bytes(self._out), bytearray()
        return out

    def rx_reasons(self) -> dict[str, int]:
        """The receiver's drops by reason (hil.protocol.DecoderStats's names)."""
        return dict(self.fw.rx_stats)

    def reboot(self) -> None:
        """A board's reset: fw_init again, what its main() runs at power-up."""
        self.fw = self._make()
        self.k_boot = self.k

    def close(self) -> None:
        pass


class PyRobot:
    def __init__(self) -> None:
        from hil.robot.emulator import Emulator, EmulatorOptions
        from twin.core.scenario import load_scenario

        self.emu = Emulator(load_scenario("line"), EmulatorOptions(firmware_rate_hz=RATE_HZ,
                                                                   telemetry_rate_hz=RATE_HZ / EVERY))
        self.fd = os.open(self.emu.port.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        self.k = 0
        self._pending = bytearray()
        self._out = bytearray()

    def send(self, data: bytes) -> None:
        self._pending += data

    def _drain(self, wait_s: float) -> None:
        while select.select([self.fd], [], [], wait_s)[0]:
            self._out += os.read(self.fd, 65536)

    def step(self, n: int = 1) -> None:
        emu = self.emu
        for _ in range(n):
            t = self.k * DT
            if self._pending:
                os.write(self.fd, bytes(self._pending))
                self._pending.clear()
                select.select([emu.port.fd], [], [], 1.0)  # the bytes have crossed the pty
            emu.t = t
            # Emulator.run's loop turn: the port, then the tick (faults and TELEMETRY in it)
            emu._service_port(t)
            emu.tick(t, self.k)
            self._drain(0.0)
            self.k += 1

    def received(self) -> bytes:
        self._drain(0.05)
        out, self._out = bytes(self._out), bytearray()
        return out

    def rx_reasons(self) -> dict[str, int]:
        return self.emu.decoder.stats.as_dict()

    def reboot(self) -> None:
        """The emulator's own reboot fault (EmulatorOptions.reboot_at_s), due now."""
        from dataclasses import replace

        emu = self.emu
        assert emu.armed_at_s is not None, "the emulator's reboot fault runs on the time since arming"
        emu.options = replace(emu.options, reboot_at_s=0.0)
        emu._robot_faults(emu.t)

    def close(self) -> None:
        os.close(self.fd)
        self.emu.port.close()


def frames(robot) -> list[protocol.Frame]:
    dec = protocol.Decoder()
    out = dec.feed(robot.received())
    assert dec.stats.resyncs == 0, dec.stats  # whatever a robot sends is well-formed
    return out


def telemetry(robot) -> list[protocol.Telemetry]:
    return [f.message for f in frames(robot) if isinstance(f.message, protocol.Telemetry)]


def hello(robot) -> protocol.Info:
    robot.send(protocol.encode(protocol.Hello(protocol.LAYOUT_HASH), 0))
    robot.step()
    (info,) = [f.message for f in frames(robot) if isinstance(f.message, protocol.Info)]
    return info


def wire(body: bytes, *, fix_crc: bool = True) -> bytes:
    if fix_crc:
        body = body[:-2] + protocol.CRC.pack(protocol.crc16(body[:-2]))
    return b"\x00" + cobs.encode(body) + b"\x00"


# -- the rules ------------------------------------------------------------------------------


def r_frames_before_hello_none(robot):
    """“TELEMETRY goes out ... from the first HELLO on.” (rule 5): nothing before it."""
    robot.step(10)
    assert frames(robot) == []


def r_hello_info(robot):
    """“The robot answers with INFO and starts streaming TELEMETRY.” with the INFO fields,
    and “the INFO that answers it echoes it”: HELLO's nonce, every bit of it."""
    for nonce in (0xDEADBEEF, 0, 0x00FF00FF):
        robot.send(protocol.encode(protocol.Hello(protocol.LAYOUT_HASH, nonce), 0))
        robot.step()
        (info,) = [f.message for f in frames(robot) if isinstance(f.message, protocol.Info)]
        assert info.hello_nonce == nonce
    assert info.layout_hash == protocol.LAYOUT_HASH and info.firmware_rate_hz == RATE_HZ
    assert info.telemetry_rate_hz == RATE_HZ // EVERY and info.watchdog_ms == 200 and info.encoder_cpr > 0
    assert info.kp == pytest.approx(0.0127) and info.ki == pytest.approx(0.1573) and info.kd == 0.0
    assert info.wheel_limit_rad_s == pytest.approx(9.9) and info.supply_voltage_v == pytest.approx(12.0)


def r_hello_of_any_length_is_answered(robot):
    """“a robot answers a HELLO of any length from 4 bytes (the hash; the nonce is read
    where it is there, 0 where it is not)”: an earlier host's 4 bytes, a later host's 12;
    3 bytes are a frame too short for its type, dropped and counted."""

    def raw_hello(payload: bytes) -> bytes:
        return wire(protocol.HEADER.pack(1, protocol.Hello.TYPE, 0) + payload + b"\0\0")

    for payload, nonce in ((struct.pack("<I", 0x3CDE434A), 0), (struct.pack("<III", 1, 0xCAFE, 7), 0xCAFE)):
        robot.send(raw_hello(payload))
        robot.step()
        (info,) = [f.message for f in frames(robot) if isinstance(f.message, protocol.Info)]
        assert info.hello_nonce == nonce
    reasons = robot.rx_reasons()
    robot.send(raw_hello(b"\x01\x02\x03"))
    robot.step()
    assert not [f for f in frames(robot) if isinstance(f.message, protocol.Info)]
    assert robot.rx_reasons()["bad_length"] == reasons["bad_length"] + 1


def r_hello_hash_not_checked(robot):
    """“The robot does not check HELLO's layout_hash; the host checks INFO's.”"""
    robot.send(protocol.encode(protocol.Hello(layout_hash=0xDEADBEEF), 0))
    robot.step()
    (info,) = [f.message for f in frames(robot) if isinstance(f.message, protocol.Info)]
    assert info.layout_hash == protocol.LAYOUT_HASH


def r_last_command_seq_zero_before_any_command(robot):
    """“last_command_seq is 0 until the first COMMAND of a session is applied.”"""
    hello(robot)
    _cmd(robot, 1.0, 1.0, protocol.ENABLE | protocol.ARM, 700)
    robot.step(EVERY)
    assert telemetry(robot)[-1].last_command_seq == 700
    hello(robot)
    robot.step(EVERY)
    assert telemetry(robot)[-1].last_command_seq == 0


def r_command_ticks(robot):
    """“Each TELEMETRY's command_ticks is the number of PID ticks that have run since the
    last COMMAND was applied, the tick this frame samples included ... previous_command_ticks
    is the number of ticks the COMMAND applied before it ran until it was superseded: 0 when
    both came between the same two ticks. Both are 0 until the session's first COMMAND is
    applied”"""
    hello(robot)
    robot.step(2 * EVERY)
    before = [t.command_ticks for t in telemetry(robot)]
    assert before == [0, 0], before

    def ticks_since(first_s: float) -> list[tuple[int, int]]:
        return [(t.command_ticks, round((t.robot_time_us * 1e-6 - first_s) / DT) + 1) for t in telemetry(robot)]

    first = robot.k * DT  # the COMMAND is applied before this tick, the next one
    _cmd(robot, 1.0, 1.0, protocol.ENABLE | protocol.ARM, 5)
    robot.step(3 * EVERY)
    got = ticks_since(first)
    assert len(got) == 3 and all(a == b for a, b in got) and got[0][0] in (1, 2), got
    _cmd(robot, 1.0, 1.0, protocol.ENABLE, 5)  # stale: not applied, the count goes on
    robot.step(EVERY)
    assert all(a == b for a, b in ticks_since(first))
    assert all(t.previous_command_ticks == 0 for t in telemetry(robot))  # none before it
    ran = robot.k - round(first / DT)  # the ticks COMMAND 5 has run when 6 comes
    first = robot.k * DT
    _cmd(robot, 0.5, 0.5, protocol.ENABLE, 6)
    robot.step(2 * EVERY)
    tel = telemetry(robot)
    assert all(a == b for a, b in ticks_since(first)) and {t.previous_command_ticks for t in tel} == {ran}
    # two COMMANDs between the same two ticks: the first ran on none
    first = robot.k * DT
    _cmd(robot, 0.25, 0.25, protocol.ENABLE, 7)
    _cmd(robot, 0.5, 0.5, protocol.ENABLE, 8)
    robot.step(EVERY)
    tel = telemetry(robot)
    assert tel[-1].last_command_seq == 8 and tel[-1].previous_command_ticks == 0
    assert all(a == b for a, b in ticks_since(first))
    hello(robot)  # a new session: no COMMAND of it yet
    robot.step(EVERY)
    tel = telemetry(robot)
    assert tel[-1].command_ticks == 0 and tel[-1].previous_command_ticks == 0
    _cmd(robot, 0.5, 0.5, protocol.ENABLE, 1)  # the session's first: none before it in the session
    robot.step(EVERY)
    tel = telemetry(robot)
    assert tel[-1].last_command_seq == 1 and tel[-1].command_ticks > 0 and tel[-1].previous_command_ticks == 0


def test_command_ticks_hold_at_65535():
    """“it stays at 65535 once it gets there”, on the C core (the emulator's is min())."""
    robot = CRobot()
    hello(robot)
    _cmd(robot, 0.0, 0.0, protocol.ENABLE, 1)
    robot.step(65534)
    robot.received()
    robot.step(EVERY * 3)
    got = [t.command_ticks for t in telemetry(robot)]
    assert got == [65535] * 3, got
    _cmd(robot, 0.0, 0.0, protocol.ENABLE, 2)
    robot.step(EVERY * 2)
    assert [t.previous_command_ticks for t in telemetry(robot)] == [65535] * 2


def r_streaming_every_n_ticks_with_the_ticks_time(robot):
    """“TELEMETRY goes out every firmware_rate_hz / telemetry_rate_hz PID ticks, right
    after the tick ... Each frame carries that tick's encoder sample and time.”"""
    hello(robot)
    robot.step(20)
    tel = telemetry(robot)
    times = [t.robot_time_us for t in tel]
    assert len(tel) == 10 and all(b - a == EVERY * 1e6 / RATE_HZ for a, b in itertools.pairwise(times))


def r_own_sequence_numbers(robot):
    """“each side numbers its own frames 0, 1, 2, ...”: INFO, TELEMETRY, PONG in one count."""
    robot.send(protocol.encode(protocol.Hello(protocol.LAYOUT_HASH), 0))
    robot.step(5)
    robot.send(protocol.encode(protocol.Ping(token=9), 1))
    robot.step(5)
    seqs = [f.seq for f in frames(robot)]
    assert seqs == list(range(len(seqs))) and len(seqs) >= 6


def r_ping_pong(robot):
    """“PONG holds two: u64 token (echoed), then u64 robot_time_us”"""
    hello(robot)
    robot.step(3)
    frames(robot)
    robot.send(protocol.encode(protocol.Ping(token=2**64 - 3), 5))
    robot.step()
    (pong,) = [f.message for f in frames(robot) if isinstance(f.message, protocol.Pong)]
    assert pong.token == 2**64 - 3 and pong.robot_time_us == round(4 * DT * 1e6)


def _drops(robot) -> int:
    robot.step(EVERY)
    return telemetry(robot)[-1].crc_failures


def _dropped_counted(robot, data: bytes) -> None:
    hello(robot)
    before = _drops(robot)
    robot.send(data)
    robot.step(EVERY)
    tel = telemetry(robot)
    assert tel[-1].crc_failures == before + 1, (before, tel[-1])
    assert all(isinstance(f, protocol.Telemetry) for f in tel)  # "no reply and no error frame"


def r_drop_crc(robot):
    """“A receiver drops a run, and counts it, when it is ... failing its CRC”"""
    body = bytearray(protocol.frame_body(protocol.Ping(token=1), 3))
    body[5] ^= 0x10
    _dropped_counted(robot, wire(bytes(body), fix_crc=False))


def r_drop_cobs(robot):
    """“... not valid COBS” (a code byte pointing past the run's end)"""
    _dropped_counted(robot, b"\x00\x09\x01\x02\x00")


def r_drop_short(robot):
    """“... shorter than 6 bytes”"""
    _dropped_counted(robot, b"\x00" + cobs.encode(b"\x01\x12\x03") + b"\x00")


def r_drop_length(robot):
    """“... of the wrong payload length for its type”"""
    _dropped_counted(robot, wire(protocol.HEADER.pack(1, protocol.Ping.TYPE, 3) + b"\x01\x02" + b"\0\0"))


def r_drop_oversize(robot):
    """“A receiver drops any run of more than 64 bytes between delimiters”, and the next
    frame still decodes."""
    _dropped_counted(robot, b"\x00" + bytes(range(1, 66)) + b"\x00")
    robot.send(protocol.encode(protocol.Ping(token=7), 9))
    robot.step()
    assert [f.message.token for f in frames(robot) if isinstance(f.message, protocol.Pong)] == [7]


def r_drop_version(robot):
    """“... of another protocol version”"""
    _dropped_counted(robot, wire(protocol.HEADER.pack(2, protocol.Ping.TYPE, 3) + bytes(8) + b"\0\0"))


def r_drop_unknown_type(robot):
    """“... of an unknown type”"""
    _dropped_counted(robot, wire(protocol.HEADER.pack(1, 0x7F, 3) + bytes(8) + b"\0\0"))


def r_empty_frame_ignored(robot):
    """“Two 0x00 bytes in a row delimit an empty frame, which is ignored.” (not counted)"""
    hello(robot)
    before = _drops(robot)
    robot.send(b"\x00" * 20)
    robot.step(EVERY)
    assert telemetry(robot)[-1].crc_failures == before


def _cmd(robot, w_l: float, w_r: float, flags: int, seq: int) -> None:
    robot.send(protocol.encode(protocol.Command(w_l, w_r, flags), seq))


def r_sequence_window(robot):
    """Rule 1: “A COMMAND is applied only if its seq is newer than the last applied one
    ... A COMMAND that is older or repeated is ignored and counted in stale_commands.”"""
    hello(robot)
    for seq in (65534, 65535, 0, 1):  # newer across the wrap
        _cmd(robot, 1.0, 1.0, protocol.ENABLE | protocol.ARM, seq)
        robot.step()
    for seq in (1, 0, 40000):  # repeated, older, and 'newer' by more than half the window
        _cmd(robot, 2.0, 2.0, protocol.ENABLE, seq)
        robot.step()
    robot.step(EVERY)
    t = telemetry(robot)[-1]
    assert t.last_command_seq == 1 and t.stale_commands == 3


def r_hello_resets_the_window(robot):
    """Rule 1: “HELLO forgets last: until a COMMAND of the session is applied there is none”."""
    hello(robot)
    _cmd(robot, 1.0, 1.0, protocol.ENABLE | protocol.ARM, 500)
    robot.step()
    hello(robot)
    _cmd(robot, 1.0, 1.0, protocol.ENABLE | protocol.ARM, 3)
    robot.step(EVERY)
    t = telemetry(robot)[-1]
    assert t.last_command_seq == 3 and t.stale_commands == 0


def _trip_tick(robot, last_cmd_k: int, ticks: int) -> int | None:
    tel = []
    for _ in range(ticks):
        robot.step()
        tel += telemetry(robot)
    k = next((round(t.robot_time_us * 1e-6 / DT) for t in tel if t.status & protocol.STATUS_WATCHDOG), None)
    if k is not None:
        t = next(t for t in tel if t.status & protocol.STATUS_WATCHDOG)
        assert not t.status & protocol.STATUS_ARMED and t.duty_left == 0.0 and t.duty_right == 0.0
    return k


def r_watchdog(robot):
    """Rule 2: “With no such COMMAND for more than watchdog_ms ... sets both duties to 0
    ... clears ARMED and sets WATCHDOG.” “at 200 Hz and 200 ms, the 41st tick after
    it”: the first TELEMETRY from that tick on reports it, none before."""
    hello(robot)
    _cmd(robot, 3.0, 3.0, protocol.ENABLE | protocol.ARM, 1)
    robot.step()
    last_k = robot.k - 1
    k = _trip_tick(robot, last_k, 60)
    assert k == last_k + 41 + (last_k + 41) % EVERY, (k, last_k)


def r_stale_does_not_feed_the_watchdog(robot):
    """Rule 2: “Only valid, newer COMMANDs feed the watchdog; a dropped or stale frame does not.”"""
    hello(robot)
    _cmd(robot, 3.0, 3.0, protocol.ENABLE | protocol.ARM, 10)
    robot.step()
    last_k = robot.k - 1
    for _ in range(30):
        _cmd(robot, 3.0, 3.0, protocol.ENABLE | protocol.ARM, 10)  # repeated: stale
        robot.send(b"\x00\x09\x01\x00")  # garbage
        robot.step(2)
    k = _trip_tick(robot, last_k, 10)
    assert k is not None and (k - last_k) * DT <= 0.2 + EVERY * DT + 1e-9


def r_watchdog_only_while_armed(robot):
    """Rule 2: “The check runs only while armed: a disarmed robot has nothing to stop,
    never sets WATCHDOG, and is not watched between HELLO and the first COMMAND with ARM”"""
    hello(robot)
    robot.step(100)  # 0.5 s after HELLO, no COMMAND
    tel = telemetry(robot)
    assert len(tel) == 50 and all(not t.status & (protocol.STATUS_WATCHDOG | protocol.STATUS_ARMED) for t in tel)
    _cmd(robot, 1.0, 1.0, protocol.ENABLE | protocol.ARM, 1)
    robot.step(EVERY * 2)
    assert telemetry(robot)[-1].status & protocol.STATUS_ARMED
    _cmd(robot, 0.0, 0.0, 0, 2)  # stop and disarm
    robot.step(100)
    tel = telemetry(robot)
    assert len(tel) == 50 and all(not t.status & (protocol.STATUS_WATCHDOG | protocol.STATUS_ARMED) for t in tel)


def r_latch(robot):
    """Rule 3: “A disarmed robot stays disarmed, whatever setpoints arrive, until a
    COMMAND carries ENABLE and ARM. That COMMAND arms it, clears WATCHDOG and resets the
    PID integrators. A COMMAND without ENABLE stops the wheels and disarms”"""
    hello(robot)
    _cmd(robot, 3.0, 3.0, protocol.ENABLE | protocol.ARM, 1)
    robot.step(60)  # the watchdog trips
    seq = 2
    for _ in range(10):
        _cmd(robot, 3.0, 3.0, protocol.ENABLE, seq)
        seq += 1
        robot.step(EVERY)
    t = telemetry(robot)[-1]
    assert not t.status & protocol.STATUS_ARMED and t.status & protocol.STATUS_WATCHDOG and t.duty_left == 0.0
    _cmd(robot, 3.0, 3.0, protocol.ENABLE | protocol.ARM, seq)
    robot.step(EVERY * 2)
    t = telemetry(robot)[-1]
    assert t.status & protocol.STATUS_ARMED and not t.status & protocol.STATUS_WATCHDOG and t.duty_left > 0.0
    _cmd(robot, 3.0, 3.0, 0, seq + 1)
    robot.step(EVERY)
    t = telemetry(robot)[-1]
    assert not t.status & protocol.STATUS_ARMED and not t.status & protocol.STATUS_WATCHDOG and t.duty_left == 0.0


def r_arm_without_enable(robot):
    """Rule 3: “A COMMAND without ENABLE stops the wheels and disarms, whatever its ARM
    bit, when it is handled: both duties are 0 from then on ... ENABLE is read first, so
    ARM without ENABLE is a stop. It leaves WATCHDOG as it was (only an arming clears it).”"""
    hello(robot)
    _cmd(robot, 3.0, 3.0, protocol.ARM, 1)  # to a disarmed robot: it stays so
    robot.step(EVERY)
    t = telemetry(robot)[-1]
    assert not t.status & protocol.STATUS_ARMED and t.last_command_seq == 1 and t.duty_left == 0.0
    _cmd(robot, 3.0, 3.0, protocol.ENABLE | protocol.ARM, 2)
    robot.step(EVERY * 2)
    assert telemetry(robot)[-1].status & protocol.STATUS_ARMED
    _cmd(robot, 3.0, 3.0, protocol.ARM, 3)  # to an armed robot: a stop
    robot.step(EVERY)
    t = telemetry(robot)[-1]
    assert not t.status & protocol.STATUS_ARMED and t.duty_left == 0.0 and t.duty_right == 0.0
    _cmd(robot, 3.0, 3.0, protocol.ENABLE | protocol.ARM, 4)
    robot.step(60)  # the watchdog trips
    _cmd(robot, 3.0, 3.0, protocol.ARM, 5)
    robot.step(EVERY)
    t = telemetry(robot)[-1]
    assert not t.status & protocol.STATUS_ARMED and t.status & protocol.STATUS_WATCHDOG


def r_enable_only_to_a_disarmed_robot_is_applied(robot):
    """Rule 1: “So an ENABLE-only COMMAND to a disarmed robot is applied: it moves
    last_command_seq and its setpoints wait, but the robot stays disarmed.”"""
    hello(robot)
    _cmd(robot, 3.0, 3.0, protocol.ENABLE, 10)
    robot.step(EVERY)
    t = telemetry(robot)[-1]
    assert t.last_command_seq == 10 and t.stale_commands == 0 and not t.status & protocol.STATUS_ARMED
    _cmd(robot, 3.0, 3.0, protocol.ENABLE | protocol.ARM, 10)  # the same seq again: stale, so 10 was applied
    robot.step(EVERY)
    t = telemetry(robot)[-1]
    assert t.stale_commands == 1 and not t.status & protocol.STATUS_ARMED
    _cmd(robot, 3.0, 3.0, protocol.ENABLE | protocol.ARM, 11)
    robot.step(EVERY * 2)
    assert telemetry(robot)[-1].status & protocol.STATUS_ARMED


def r_range(robot):
    """Rule 4: “A setpoint that is not finite is applied as 0, and so is the other
    setpoint of the same COMMAND ... One beyond the wheel's limit (INFO's
    wheel_limit_rad_s, 9.9 rad/s here) is clamped to it. Either sets COMMAND_REJECTED
    in the next TELEMETRY.”"""
    hello(robot)
    _cmd(robot, 1.0, 1.0, protocol.ENABLE | protocol.ARM, 1)
    robot.step(EVERY)
    assert not telemetry(robot)[-1].status & protocol.STATUS_COMMAND_REJECTED
    for seq, (wl, wr) in enumerate([(math.nan, 1.0), (math.inf, 1.0), (50.0, -50.0)], start=2):
        _cmd(robot, wl, wr, protocol.ENABLE, seq)
        robot.step(EVERY)
        assert telemetry(robot)[-1].status & protocol.STATUS_COMMAND_REJECTED, (wl, wr)
        robot.step(EVERY)
        assert not telemetry(robot)[-1].status & protocol.STATUS_COMMAND_REJECTED  # one report, then clear
    for seq in range(5, 25):  # 1 s at +9.9/-9.9, fed: the wheels are driven, not stopped
        _cmd(robot, 50.0, -50.0, protocol.ENABLE, seq)
        robot.step(10)
    t = telemetry(robot)[-1]
    assert t.status & protocol.STATUS_ARMED
    assert t.duty_left > 0.0 > t.duty_right


def r_set_gains(robot):
    """SET_GAINS: “The robot always answers with GAINS_ACK. Gains that are not finite, or
    are negative, are rejected, and one such gain rejects all three: none changes, and
    GAINS_ACK reports the gains still in force.”"""
    hello(robot)
    robot.send(protocol.encode(protocol.SetGains(0.02, 0.2, 0.0), 7))
    robot.step()
    (ack,) = [f.message for f in frames(robot) if isinstance(f.message, protocol.GainsAck)]
    assert ack.acked_seq == 7 and ack.result == protocol.GAINS_OK and ack.kp == pytest.approx(0.02)
    for seq, g in enumerate([(math.nan, 0.1, 0.0), (0.1, -1.0, 0.0), (0.1, 0.1, math.inf)], start=8):
        robot.send(protocol.encode(protocol.SetGains(*g), seq))
        robot.step()
        (ack,) = [f.message for f in frames(robot) if isinstance(f.message, protocol.GainsAck)]
        assert ack.acked_seq == seq and ack.result == protocol.GAINS_REJECTED and ack.kp == pytest.approx(0.02)
        # “one such gain rejects all three: none changes”: the two good ones did not take
        assert ack.ki == pytest.approx(0.2) and ack.kd == 0.0
    assert hello(robot).kp == pytest.approx(0.02)


def r_set_gains_takes_minus_zero(robot):
    """“-0.0 is not negative (IEEE 754: -0.0 >= 0), so it is accepted, as 0.”"""
    hello(robot)
    robot.send(protocol.encode(protocol.SetGains(0.02, 0.2, -0.0), 7))
    robot.step()
    (ack,) = [f.message for f in frames(robot) if isinstance(f.message, protocol.GainsAck)]
    assert ack.result == protocol.GAINS_OK and ack.kd == 0.0 and ack.kp == pytest.approx(0.02)


def r_first_command_of_a_session_any_seq(robot):
    """“the session's first COMMAND is applied whatever its seq (0, 40 000 or any other)”"""
    for seq, flags in ((0, protocol.ENABLE | protocol.ARM), (40_000, protocol.ENABLE | protocol.ARM), (0, 0)):
        hello(robot)
        robot.step(EVERY)
        before = telemetry(robot)[-1].stale_commands
        _cmd(robot, 0.5, 0.5, flags, seq)
        robot.step(EVERY)
        t = telemetry(robot)[-1]
        # applied: it runs (command_ticks, since last_command_seq 0 would read the same
        # either way), and it is not counted stale
        assert t.last_command_seq == seq and t.command_ticks > 0 and t.stale_commands == before, (seq, t)
        assert bool(t.status & protocol.STATUS_ARMED) == bool(flags & protocol.ARM), (seq, t)


def r_robot_to_host_types_are_ignored(robot):
    """Frames of robot-to-host types are valid (“Robot to host: INFO 0x02, TELEMETRY 0x20,
    GAINS_ACK 0x21, PONG 0x22.”) but have nothing to do: no answer, no count."""
    hello(robot)
    before = _drops(robot)
    robot.send(protocol.encode(protocol.Pong(token=1, robot_time_us=2), 3) + protocol.encode(protocol.Telemetry(), 4))
    robot.step(EVERY)
    tel = frames(robot)
    assert all(isinstance(f.message, protocol.Telemetry) for f in tel) and tel[-1].message.crc_failures == before


def r_seq_spans_types_and_survives_hello(robot):
    """“One counter numbers every frame the robot sends, whatever its type, and HELLO
    does not restart it”: INFO, TELEMETRY, GAINS_ACK, PONG and a second INFO in one count."""
    robot.send(protocol.encode(protocol.Hello(protocol.LAYOUT_HASH), 0))
    robot.step(3)
    robot.send(protocol.encode(protocol.SetGains(0.02, 0.2, 0.0), 1) + protocol.encode(protocol.Ping(token=9), 2))
    robot.step(3)
    robot.send(protocol.encode(protocol.Hello(protocol.LAYOUT_HASH), 3))
    robot.step(3)
    got = frames(robot)
    kinds = {type(f.message) for f in got}
    assert {protocol.Info, protocol.Telemetry, protocol.GainsAck, protocol.Pong} <= kinds
    assert [f.seq for f in got] == list(range(len(got)))
    second_info = [f for f in got if isinstance(f.message, protocol.Info)][1]
    assert second_info.seq > 0  # a restart on HELLO would have made it 0 again


def r_mid_session_hello(robot):
    """“A HELLO in mid-session is answered like the first: INFO again, last_command_seq
    back to 0. It does not disarm, and it does not feed the watchdog”"""
    hello(robot)
    _cmd(robot, 3.0, 3.0, protocol.ENABLE | protocol.ARM, 500)
    robot.step()
    last_k = robot.k - 1
    robot.step(EVERY * 2)
    assert telemetry(robot)[-1].status & protocol.STATUS_ARMED
    info = hello(robot)  # exactly one INFO, with the same settings
    assert info.layout_hash == protocol.LAYOUT_HASH and info.watchdog_ms == 200
    robot.step(EVERY)
    t = telemetry(robot)[-1]
    assert t.status & protocol.STATUS_ARMED and t.last_command_seq == 0 and t.duty_left != 0.0
    tel = []
    for _ in range(8):  # HELLOs every 5 ticks and no COMMAND: the watchdog trips on time
        robot.send(protocol.encode(protocol.Hello(protocol.LAYOUT_HASH), 0))
        robot.step(5)
        tel += telemetry(robot)
    k = next(round(t.robot_time_us * 1e-6 / DT) for t in tel if t.status & protocol.STATUS_WATCHDOG)
    assert k == last_k + 41 + (last_k + 41) % EVERY, (k, last_k)


def r_foreign_hash_hello_starts_a_session(robot):
    """“A HELLO whose layout_hash is not the robot's own starts a session all the same”"""
    robot.step(4)
    assert frames(robot) == []
    robot.send(protocol.encode(protocol.Hello(layout_hash=0x12345678), 0))
    robot.step(EVERY * 3)
    got = [f.message for f in frames(robot)]
    assert isinstance(got[0], protocol.Info) and got[0].layout_hash == protocol.LAYOUT_HASH
    assert len([m for m in got if isinstance(m, protocol.Telemetry)]) == 3


def r_short_is_counted_after_decoding(robot):
    """“shorter than 6 bytes” is the decoded body's length, counted with the wrong
    lengths: a 5-byte body is 6 bytes of COBS; a 6-byte body fails its CRC instead."""
    hello(robot)
    before = _drops(robot)
    reasons = robot.rx_reasons()
    robot.send(b"\x00" + cobs.encode(b"\x01\x12\x03\x00\x07") + b"\x00")  # 5 bytes decoded, 7 encoded
    robot.step(EVERY)
    after = robot.rx_reasons()
    assert after["bad_length"] == reasons["bad_length"] + 1 and after["crc_failures"] == reasons["crc_failures"]
    robot.send(b"\x00" + cobs.encode(b"\x01\x12\x03\x00\x07\x08") + b"\x00")  # 6 bytes: long enough
    robot.step(EVERY)
    last = robot.rx_reasons()
    assert last["bad_length"] == after["bad_length"] and last["crc_failures"] == after["crc_failures"] + 1
    assert telemetry(robot)[-1].crc_failures == before + 2


def r_oversize_is_one_drop(robot):
    """“A run of more than 64 bytes ... is counted once, in crc_failures, however long it
    is”: 64 bytes is decoded (and fails), 65 and 300 are oversize."""
    hello(robot)
    before = _drops(robot)
    reasons = robot.rx_reasons()
    robot.send(b"\x00" + bytes([0x40]) + bytes(range(1, 64)) + b"\x00")  # 64 bytes, valid COBS
    robot.step(EVERY)
    r64 = robot.rx_reasons()
    assert r64["oversize"] == reasons["oversize"] and r64["crc_failures"] == reasons["crc_failures"] + 1
    robot.send(b"\x00" + bytes([0x41]) + bytes(range(1, 65)) + b"\x00")  # 65
    robot.send(b"\x00" + b"\x05" * 300 + b"\x00")
    robot.step(EVERY)
    r = robot.rx_reasons()
    assert r["oversize"] == reasons["oversize"] + 2
    assert telemetry(robot)[-1].crc_failures == before + 3


def r_streaming_does_not_stop(robot):
    """“Once started, TELEMETRY does not stop for a host gone quiet, nor for the
    watchdog: only a reset of the robot ends it”"""
    hello(robot)
    _cmd(robot, 1.0, 1.0, protocol.ENABLE | protocol.ARM, 1)
    robot.step(EVERY)
    frames(robot)
    robot.step(1000)  # 5 s of silence from the host, past its watchdog many times over
    tel = telemetry(robot)
    assert len(tel) == 1000 // EVERY and tel[-1].status & protocol.STATUS_WATCHDOG


def r_clock_from_boot(robot):
    """“robot_time_us counts from the robot's boot, not from HELLO”"""
    robot.step(51)  # 0.255 s after boot, before any HELLO
    robot.send(protocol.encode(protocol.Hello(protocol.LAYOUT_HASH), 0))
    robot.step(EVERY)
    (first, *_) = telemetry(robot)
    assert first.robot_time_us >= 51 * DT * 1e6 - 1


def r_reset_starts_afresh(robot):
    """“After a reset the robot is as at power-up: silent until a HELLO, disarmed, its
    clock, its encoder counters and its frame seq from 0, the boot gains in force”"""
    hello(robot)
    robot.send(protocol.encode(protocol.SetGains(0.02, 0.2, 0.0), 1))
    _cmd(robot, 2.0, 2.0, protocol.ENABLE | protocol.ARM, 2)
    robot.step(40)
    t = telemetry(robot)[-1]
    assert t.status & protocol.STATUS_ARMED and t.robot_time_us >= 39 * DT * 1e6
    robot.reboot()
    robot.step(10)
    assert frames(robot) == []
    robot.send(protocol.encode(protocol.Hello(protocol.LAYOUT_HASH), 0))
    robot.step(EVERY * 2)
    got = frames(robot)
    assert got[0].seq == 0 and isinstance(got[0].message, protocol.Info)
    assert got[0].message.kp == pytest.approx(0.0127) and got[0].message.ki == pytest.approx(0.1573)
    tel = [f.message for f in got if isinstance(f.message, protocol.Telemetry)]
    assert tel[0].robot_time_us <= 12 * DT * 1e6 and not tel[0].status & protocol.STATUS_ARMED
    assert tel[0].last_command_seq == 0 and tel[0].stale_commands == 0


RULES = [r_frames_before_hello_none, r_hello_info, r_hello_of_any_length_is_answered, r_hello_hash_not_checked,
         r_last_command_seq_zero_before_any_command, r_command_ticks, r_first_command_of_a_session_any_seq,
         r_set_gains_takes_minus_zero, r_streaming_every_n_ticks_with_the_ticks_time,
         r_own_sequence_numbers, r_ping_pong, r_drop_crc, r_drop_cobs, r_drop_short, r_drop_length,
         r_drop_oversize, r_drop_version, r_drop_unknown_type, r_empty_frame_ignored, r_sequence_window,
         r_hello_resets_the_window, r_watchdog, r_watchdog_only_while_armed, r_stale_does_not_feed_the_watchdog,
         r_latch, r_arm_without_enable, r_enable_only_to_a_disarmed_robot_is_applied, r_range, r_set_gains,
         r_robot_to_host_types_are_ignored, r_seq_spans_types_and_survives_hello, r_mid_session_hello,
         r_foreign_hash_hello_starts_a_session, r_short_is_counted_after_decoding, r_oversize_is_one_drop,
         r_streaming_does_not_stop, r_clock_from_boot, r_reset_starts_afresh]

def _cases():
    for rule in RULES:
        name = rule.__name__.removeprefix("r_")
        yield pytest.param("c", rule, id=f"c-{name}")
        yield pytest.param("python", rule, id=f"python-{name}")


@pytest.mark.parametrize("impl, rule", list(_cases()))
def test_conformance(impl, rule):
    robot = CRobot() if impl == "c" else PyRobot()
    try:
        rule(robot)
    finally:
        robot.close()


def test_every_rule_quotes_the_document():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    doc = " ".join(text.replace("`", "").replace("**", "").split())
    for rule in RULES:
        quotes = re.findall(r"“(.*?)”", rule.__doc__, re.S)
        assert quotes, rule.__name__
        for q in quotes:
            plain = " ".join(q.replace("...", "\0").split())
            assert all(part.strip() in doc for part in plain.split("\0")), (rule.__name__, q)



def test_the_emulators_info_is_the_documents_example_byte_for_byte():
    """docs/protocol.md's INFO example is what the emulator (firmware 0.7.0, the model's
    defaults) sends, wheel limit and supply included."""
    from helpers import doc_examples

    (wire,) = [w for name, _kv, _body, w in doc_examples() if name == "INFO"]
    robot = PyRobot()
    try:
        robot.send(protocol.encode(protocol.Hello(protocol.LAYOUT_HASH, 0x2A5C91E7), 0))  # the example's nonce
        robot.step()
        got = robot.received()
    finally:
        robot.close()
    assert got.startswith(wire), (got.hex(" "), wire.hex(" "))


class _BackloggedRobot:
    """A robot on a pty that, on HELLO, first sends what a relay (socat) still held from
    the previous session: ARMED TELEMETRY with a far clock and rising stale_commands and
    that session's INFO (another HELLO's nonce, other gains), then its INFO, then fresh
    TELEMETRY at 100 Hz. It records every frame the host sends."""

    STALE = 410  # what one session through a socat pair received

    def __init__(self) -> None:
        import threading

        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        self._slave = slave
        self.got: list[protocol.Frame] = []
        self._seq = protocol.SeqCounter()
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _send(self, m: protocol.Message) -> None:
        os.write(self.master, protocol.encode(m, self._seq.take()))

    def _run(self) -> None:
        import time

        dec, streaming, k, stale_n = protocol.Decoder(), False, 0, 0
        next_t = time.monotonic()
        while not self._stop:
            if select.select([self.master], [], [], 0.002)[0]:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    return
                for f in dec.feed(data):
                    self.got.append(f)
                    if isinstance(f.message, protocol.Hello) and not streaming:
                        for i in range(self.STALE):  # the old session's frames, still in the relay
                            self._send(protocol.Telemetry(robot_time_us=50_000_000 + 10_000 * i,
                                                          status=protocol.STATUS_ARMED,
                                                   last_command_seq=9000, stale_commands=i))
                        info = dict(layout_hash=protocol.LAYOUT_HASH, encoder_cpr=6400, firmware_rate_hz=200,
                                    telemetry_rate_hz=100, watchdog_ms=200, ki=0.1573, kd=0.0,
                                    wheel_limit_rad_s=9.9, supply_voltage_v=12.0)
                        self._send(protocol.Info(**info, kp=0.5, hello_nonce=f.message.nonce ^ 1))  # the old one
                        self._send(protocol.Info(**info, kp=0.0127, hello_nonce=f.message.nonce))
                        streaming = True
                    elif isinstance(f.message, protocol.Ping):
                        self._send(protocol.Pong(token=f.message.token, robot_time_us=10_000 * k))
            if streaming and time.monotonic() >= next_t:
                # a driver elsewhere whose COMMANDs read as stale: stale_commands rises
                stale_n += 1
                self._send(protocol.Telemetry(robot_time_us=10_000 * k, stale_commands=stale_n))
                k += 1
                next_t += 0.01

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=2)
        os.close(self.master)
        os.close(self._slave)


def test_the_host_ignores_frames_before_info_and_a_passive_host_sends_no_command():
    """“the host ignores every frame that arrives before an INFO” and “twin hil --passive
    sends HELLO, SET_GAINS only if given --gains, and the PINGs of step 4; never a
    COMMAND”: the real host (hil.host.Host, as `twin hil --passive` runs it) against a
    robot whose first answer to HELLO is 410 stale frames of the run before. And “a host
    reports its own session's as what they rose by over its frames”."""
    from hil.host import Host, HostOptions
    from twin.core.scenario import load_scenario

    robot = _BackloggedRobot()
    try:
        host = Host(load_scenario("line"), HostOptions(port=robot.path, duration_s=1.0, passive=True))
        link = host.run().metrics["link"]
    finally:
        robot.close()
    core = host.core
    times = core.log["robot_time_s"][: core.rows]
    assert core.rows > 20 and max(times) < 10.0, (core.rows, max(times))  # no stale frame reached the core
    sent = [type(f.message) for f in robot.got]
    assert sent == [protocol.Hello] + [protocol.Ping] * 5, sent  # no COMMAND, and no HELLO for others' stale COMMANDs
    # the INFO that answered its own HELLO, not the earlier session's still in the relay
    assert core.record.gains["kp"] == 0.0127 and host.stale_infos == 1 and link["stale_infos"] == 1
    # “HELLO resets none of them”: the run reports what they rose by in it, and the totals
    assert 0 < link["robot"]["stale_commands"] < link["robot_since_boot"]["stale_commands"], link


def test_the_conformance_list_names_tests_that_exist():
    """docs/protocol.md's Conformance section: every `file::function` it names is a
    function defined at the top of that file, and every r_ rule there is in RULES (so it
    runs on both robots); and every rule in RULES is listed, so the list cannot rot."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    text = (root / "docs" / "protocol.md").read_text()
    section = text.split("\n## Conformance\n", 1)[1].split("\n## ", 1)[0]
    items = re.findall(r"^\d+\. ", section, re.M)
    named = re.findall(r"`(tests/[\w/]+\.py)::(\w+)`", section)
    assert len(items) >= 20 and len(named) >= len(items), (len(items), len(named))
    defined: dict[str, set[str]] = {}
    for path, func in named:
        if path not in defined:
            tree = ast.parse((root / path).read_text())
            defined[path] = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
        assert func in defined[path], f"{path}::{func} is named in docs/protocol.md but not defined"
    rules = {r.__name__ for r in RULES}
    listed = {f for p, f in named if p == "tests/hil/test_conformance.py" and f.startswith("r_")}
    assert listed <= rules, listed - rules
    assert rules <= listed, f"rules not in the Conformance section: {sorted(rules - listed)}"
