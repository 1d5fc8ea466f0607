"""ROSArduinoBridge's text protocol both ways: the twin behind a pty, and the host's client.

    emu = RabEmulator(load_scenario("line"), RabEmulatorOptions(encoder_cpr=3436))
    print("PORT", emu.port.path); emu.run()              # until stop(), SIGTERM or duration_s

    with RabClient.open("/dev/ttyACM0") as board:        # or the emulator's pty
        board.connect(timeout_s=5.0)                      # polls `b`, then probes `e`
        board.set_pid(20, 12, 0, 50)
        left, right = board.read_encoders()
        board.set_speeds_ticks(*SpeedToTicks(3436)(w_left, w_right))

The emulator is `twin.plant.Plant` with `twin.firmwares.ros_arduino_bridge.RosArduinoBridge`
(the same objects `twin sim` can run), polled every firmware period (1 ms, the firmware's
millis()) against the wall clock. The wire is paced at the baud rate both ways: each
byte received becomes the firmware's one 10-bit character time after the previous one
(or after it was written, whichever is later), and each reply byte leaves one character
time after the one before, so `e` and its reply take what a UART takes (16 bytes at
57600 baud: 2.8 ms). `reset_on_open` models the Arduino's DTR reset: with the emulator's
own pty, a client opening the port reboots the board, whose bootloader swallows what
arrives for `boot_s` before the sketch answers. Console lines go to stderr.

The client is a transaction per command, as diffdrive_arduino does it (flush, write,
read to `\\n`), with three failures told apart: no reply within the timeout
(`ReplyTimeout`, a `LinkFailure`: treat it as a lost link), `Invalid Command` (the board
was built without USE_BASE, or without the command), and a reply that does not parse.
The link has no CRC, no sequence numbers and no robot clock: docs/ros_arduino_bridge.md
says what that costs.

The host's control loop for this dialect is `hil.rab_host.RabHost` (`twin hil
--firmware ros_arduino_bridge`); without a wire, `twin sim --set
firmware.kind=ros_arduino_bridge` runs the same firmware model under the same law.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import select
import sys
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import serial

from twin.config import resolve
from twin.firmwares import with_kind
from twin.firmwares.ros_arduino_bridge import RosArduinoBridge, RosArduinoBridgeConfig
from twin.model import load_robot
from twin.plant import Plant
from twin.scenario import Scenario

from .emulator import PortGone, RawPort
from .host import HilInputError, LinkFailure
from .sniff import OUR_BAUD, dialect_hint, looks_like, probe_frame

# the emulator ----------------------------------------------------------------------------


@dataclass(frozen=True)
class RabEmulatorOptions:
    """encoder_cpr: None for the model's. reset_on_open: a client opening the port reboots
    the board (own pty only: a device path cannot see the other end open). boot_s: the
    bootloader's time before the sketch runs (Uno/optiboot and Mega boards: 1.5-2 s)."""

    speed: float = 1.0
    duration_s: float | None = None
    #: None: the scenario's [firmware] (or the model's, or the kind's default)
    encoder_cpr: int | None = None
    baud: int | None = None
    use_base: bool | None = None
    raw_pwm_command: bool | None = None
    reset_on_open: bool = False
    boot_s: float = 1.6
    seed: int = 0


class RabEmulator:
    """The twin speaking ROSArduinoBridge on a pty (or a device path, e.g. a socat end)."""

    def __init__(self, scenario: Scenario, options: RabEmulatorOptions | None = None, *,
                 port_path: str | None = None) -> None:
        self.options = opt = options or RabEmulatorOptions()
        if not (math.isfinite(opt.speed) and opt.speed > 0):
            raise ValueError(f"speed must be > 0, got {opt.speed:g}")
        if opt.reset_on_open and port_path is not None:
            raise ValueError("reset_on_open needs the emulator's own pty: a device path cannot see the other end open")
        self.scenario = sc = scenario
        self.robot = load_robot(sc.model, timestep_s=sc.physics_timestep_s)
        over = {k: v for k, v in (("encoder_cpr", opt.encoder_cpr), ("baud", opt.baud), ("use_base", opt.use_base),
                                  ("raw_pwm_command", opt.raw_pwm_command)) if v is not None}
        set_here = opt.encoder_cpr is not None or sc.firmware.get("encoder_cpr") is not None
        self.cpr_source = "set" if set_here else "the model's"
        sc = replace(sc, firmware=with_kind(sc.firmware, RosArduinoBridgeConfig.kind))
        self.config = resolve(sc, self.robot, firmware_overrides=over).firmware
        self.firmware = RosArduinoBridge(self.config)
        # the plant counts at the firmware's encoder resolution (Plant takes it from the config)
        self.plant = Plant(self.robot, self.firmware, seed=sc.seed)
        self.plant.reset(sc.x0_m, sc.y0_m, sc.theta0_rad)
        self.port = RawPort(port_path)
        self._client_open = True
        self._gone = False
        if opt.reset_on_open:
            os.close(self.port._slave)  # unheld, the master reads EIO until a client opens the slave
            self.port._slave = None
            self._client_open = False
        self.byte_s = self.config.byte_time_s / opt.speed
        self._rx: collections.deque[tuple[float, int]] = collections.deque()
        self._rx_free = 0.0
        self._tx = bytearray()
        self._tx_due = 0.0  # when the first byte of _tx has left
        self.t = 0.0
        self._stop = False
        self.stopped_by: int | None = None
        self.stats = {"bytes_in": 0, "bytes_out": 0, "commands": 0, "invalid": 0, "reboots": 0}
        self._was_moving = False
        self._overflows = 0
        self._undefined = 0

    def stop(self, signum: int | None = None, _frame=None) -> None:
        """Stop at the next loop turn; `signum` (a signal handler's) is kept for the exit
        code: 130 after Ctrl-C, 143 after SIGTERM, as every command of twin has."""
        self._stop = True
        self.stopped_by = signum

    def banner(self) -> str:
        c = self.config
        build = "USE_BASE" if c.use_base else "without USE_BASE"
        return (f"emulator: ROSArduinoBridge ({build}{', o' if c.raw_pwm_command else ''}) at {c.baud} baud, "
                f"encoder {c.encoder_cpr} counts/rev ({self.cpr_source}), PID {c.kp}:{c.kd}:{c.ki}:{c.ko} every "
                f"{c.pid_interval_ms} ms, auto-stop {c.auto_stop_interval_ms} ms, {c.motor_driver} bridge "
                f"({c.battery_voltage_v:g} V less {c.driver_drop_v:g} V)")

    def _say(self, text: str) -> None:
        print(f"emulator: t={self.t:.3f} s {text}", file=sys.stderr, flush=True)

    def run(self) -> dict:
        opt, fw = self.options, self.firmware
        dt = fw.period_s
        wall_dt = dt / opt.speed
        start = time.perf_counter()
        k = 0
        while not self._stop:
            now = time.perf_counter()
            self._receive(now)
            self._process(now)
            self._send(now)
            if now >= start + k * wall_dt:
                self.t = t = k * dt
                if opt.duration_s is not None and t >= opt.duration_s:
                    break
                self.plant.tick()
                self._console()
                k += 1
            self._wait(start + k * wall_dt)
        fw.run_line(b"m 0 0", now_s=self.t)  # the motors stop before the port closes
        self.port.close()
        return self.stats

    # the wire --------------------------------------------------------------------------

    def _receive(self, now: float) -> None:
        if self._gone:
            if not self.port.reopen():
                return
            self._gone = False
            self._say(f"port {self.port.device_path} is back")
        try:
            data = self.port.read()
        except PortGone:
            if self.port.device_path is not None:
                self._gone = True  # one end of a pair went away: keep the robot, wait for the path
                self._say(f"port {self.port.device_path} went away")
            elif self._client_open:
                self._client_open = False
                self._say("port closed by the client")
            return
        if not self._client_open:
            self._client_open = True  # EIO gave way: somebody opened the slave, DTR fell
            self.stats["reboots"] += 1
            self.firmware.reboot(now_s=self.t, boot_s=self.options.boot_s)
            self._rx.clear()
            self._tx.clear()
            self._say(f"port opened: DTR reset, {self.options.boot_s:g} s of bootloader")
        if not data:
            return
        self.stats["bytes_in"] += len(data)
        free = max(now, self._rx_free)
        for b in data:
            free += self.byte_s
            self._rx.append((free, b))
        self._rx_free = free

    def _process(self, now: float) -> None:
        rx, fw = self._rx, self.firmware
        while rx and rx[0][0] <= now:
            at, b = rx.popleft()
            reply = fw.feed(bytes((b,)), now_s=self.t)
            if reply:
                self.stats["commands"] += 1
                if reply == b"Invalid Command\r\n":
                    self.stats["invalid"] += 1
                if not self._tx:
                    # the reply starts as its command's CR has arrived: loop() runs in microseconds
                    self._tx_due = at + self.byte_s
                self._tx += reply

    def _send(self, now: float) -> None:
        if not self._tx:
            return
        n = min(len(self._tx), int((now - self._tx_due) / self.byte_s) + 1) if now >= self._tx_due else 0
        if n <= 0:
            return
        with contextlib.suppress(PortGone):  # a client that left loses its reply, as on a wire
            self.port.write(bytes(self._tx[:n]))
        self.stats["bytes_out"] += n
        del self._tx[:n]
        self._tx_due += n * self.byte_s

    def _wait(self, tick_at: float) -> None:
        """Until the next tick, the next received byte's end or the next byte out is due."""
        deadline = tick_at
        if self._rx:
            deadline = min(deadline, self._rx[0][0])
        if self._tx:
            deadline = min(deadline, self._tx_due)
        wait = deadline - time.perf_counter()
        if wait <= 0:
            return
        if self.port.fd >= 0 and self._client_open and not self._gone:
            select.select([self.port.fd], [], [], wait)
        else:
            time.sleep(wait)  # an unheld pty with nobody on it is always "readable" (EIO)

    def _console(self) -> None:
        fw = self.firmware
        if fw.moving != self._was_moving:
            self._was_moving = fw.moving
            why = "moving" if fw.moving else ("auto-stop: no m for 2 s" if fw.watchdog_tripped else "stopped")
            self._say(why)
        if fw.parser.overflows != self._overflows:
            self._overflows = fw.parser.overflows
            self._say(f"argument longer than its buffer: {self._overflows} bytes dropped so far "
                      f"(a board would overwrite memory)")
        if len(fw.undefined) != self._undefined:
            self._undefined = len(fw.undefined)
            self._say(fw.undefined[-1])


# the host's client -----------------------------------------------------------------------


class ReplyTimeout(LinkFailure):
    """No reply line within the timeout: as a lost link."""


class InvalidCommand(HilInputError):
    """The board answered `Invalid Command`."""


class BadReply(HilInputError):
    """A reply that does not parse as the command's."""


class RabClient:
    """The host side of ROSArduinoBridge: one transaction per command. Not thread-safe."""

    def __init__(self, port: serial.SerialBase, url: str, *, timeout_s: float = 1.0) -> None:
        self.port = port
        self.url = url
        self.timeout_s = timeout_s
        self.latency_s: collections.deque[float] = collections.deque(maxlen=100_000)
        #: what a session recorder sees: on_send(t, line bytes), on_receive(t, reply bytes),
        #: t from time.perf_counter; last_send_t is the last request's t
        self.on_send: Any = None
        self.on_receive: Any = None
        self.last_send_t = 0.0

    @classmethod
    def open(cls, url: str, *, baud: int = 57600, timeout_s: float = 1.0) -> RabClient:
        try:
            port = serial.serial_for_url(url, baudrate=baud, timeout=timeout_s, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as e:
            raise HilInputError(f"cannot open serial port {url}: {e}") from None
        return cls(port, url, timeout_s=timeout_s)

    def close(self) -> None:
        with contextlib.suppress(serial.SerialException, OSError):
            self.port.close()

    def __enter__(self) -> RabClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def transact(self, line: str, *, timeout_s: float | None = None) -> str:
        """Flush, send `line` + CR, read to LF: the reply without its CR LF. ReplyTimeout
        if no LF within the timeout (what arrived is in the message)."""
        p = self.port
        p.timeout = self.timeout_s if timeout_s is None else timeout_s
        try:
            p.reset_input_buffer()  # a late reply to an earlier line must not answer this one
            wire = line.encode("ascii") + b"\r"
            t0 = self.last_send_t = time.perf_counter()
            if self.on_send is not None:
                self.on_send(t0, wire)
            p.write(wire)
            got = p.read_until(b"\n")
            if self.on_receive is not None:
                self.on_receive(time.perf_counter(), bytes(got))
        except (serial.SerialException, OSError) as e:
            raise LinkFailure(f"serial port {self.url}: {e}") from None
        if not got.endswith(b"\n"):
            raise ReplyTimeout(f"no reply to {line!r} from {self.url} within {p.timeout:g} s"
                               + (f" (got {bytes(got)!r})" if got else ""))
        self.latency_s.append(time.perf_counter() - t0)
        return got.decode("ascii", "replace").rstrip("\r\n")

    def _checked(self, line: str) -> str:
        reply = self.transact(line)
        if reply == "Invalid Command":
            raise InvalidCommand(f"the board answered 'Invalid Command' to {line!r}: built without USE_BASE"
                                 + (" or without the fork's o command?" if line.startswith("o") else "?"))
        return reply

    def _ok(self, line: str) -> None:
        reply = self._checked(line)
        if reply != "OK":
            raise BadReply(f"reply to {line!r} does not parse: expected 'OK', got {reply!r}")

    def wait_for_board(self, *, timeout_s: float = 5.0, poll_s: float = 0.25) -> int:
        """Poll `b` until the board answers its baud (a board resetting on open is ~2 s in
        its bootloader). Returns the baud; HilInputError if nothing sensible came."""
        deadline = time.monotonic() + timeout_s
        heard = None
        while True:
            try:
                reply = self.transact("b", timeout_s=min(poll_s, max(0.01, deadline - time.monotonic())))
            except ReplyTimeout:
                reply = None
            if reply is not None:
                if reply.strip().isdigit():
                    return int(reply)
                heard = reply
            if time.monotonic() >= deadline:
                break
        ours = self._sniff_ours()
        if ours is not None:
            raise HilInputError(dialect_hint("dspic", self.url, baud=None if ours == self.port.baudrate else ours))
        if heard is None:
            raise ReplyTimeout(f"no answer from {self.url} to 'b' within {timeout_s:g} s: no board, the wrong "
                               f"port, the wrong baud, or still in its bootloader")
        raise BadReply(f"{self.url} answers 'b' with {heard!r}: not ROSArduinoBridge (or the wrong baud)")

    def _sniff_ours(self, wait_s: float = 0.5) -> int | None:
        """The baud at which this project's protocol answers a HELLO here (hil.sniff), at
        this port's baud or at that protocol's own (921 600), or None: a robot of the other
        dialect is silent to text lines."""
        p = self.port
        first = p.baudrate
        for baud in dict.fromkeys((first, OUR_BAUD)):
            try:
                p.baudrate = baud
                p.reset_input_buffer()
                p.write(probe_frame())
                p.timeout = wait_s
                heard = p.read(4096)
            except (serial.SerialException, OSError, ValueError):
                continue
            if looks_like(heard) == "dspic":
                return baud
        with contextlib.suppress(serial.SerialException, OSError, ValueError):
            p.baudrate = first
        return None

    def connect(self, *, timeout_s: float = 5.0) -> int:
        """wait_for_board, then `e` to tell a USE_BASE build from one without."""
        baud = self.wait_for_board(timeout_s=timeout_s)
        self.read_encoders()
        return baud

    def read_encoders(self) -> tuple[int, int]:
        reply = self._checked("e")
        parts = reply.split(" ")
        try:
            left, right = (int(x) for x in parts)
        except ValueError:
            raise BadReply(f"reply to 'e' does not parse: expected two integers, got {reply!r}") from None
        return left, right

    def set_speeds_ticks(self, left: int, right: int) -> None:
        self._ok(f"m {_integer('left', left)} {_integer('right', right)}")

    def set_pwm(self, left: int, right: int) -> None:
        self._ok(f"o {_integer('left', left)} {_integer('right', right)}")

    def reset_encoders(self) -> None:
        self._ok("r")

    def set_pid(self, kp, kd, ki, ko) -> None:
        """`u kp:kd:ki:ko`: integers, as the firmware's atoi reads them (2.5 would be 2)."""
        gains = [_integer(n, v) for n, v in (("kp", kp), ("kd", kd), ("ki", ki), ("ko", ko))]
        if gains[3] == 0:
            raise ValueError("ko must not be 0: the firmware divides by it")
        self._ok("u " + ":".join(str(g) for g in gains))


def _integer(name: str, value) -> int:
    if isinstance(value, bool) or not float(value).is_integer():
        raise ValueError(f"{name} must be an integer (ROSArduinoBridge reads it with atoi), got {value!r}")
    v = int(value)
    if not -32768 <= v <= 32767:
        raise ValueError(f"{name} must fit the board's 16-bit int, got {v}")
    return v


def measure_latency(board: RabClient, *, n: int = 1000, drive_ticks: int = 300, settle_s: float = 3.0) -> dict:
    """Request-to-reply time of `e` (and of `m`, every tenth), in ms, with the wheels
    turning at `drive_ticks` per frame so the counts have their working length; and the
    wire time of each, so "never faster than the wire" can be checked. For `twin bench`."""
    t_end = time.monotonic() + settle_s
    while time.monotonic() < t_end:
        board.set_speeds_ticks(drive_ticks, -drive_ticks)
        time.sleep(0.05)
    byte_ms = 10.0 / board.port.baudrate * 1e3
    e, m, wire = [], [], []
    try:
        for k in range(n):
            t0 = time.perf_counter()
            left, right = board.read_encoders()
            e.append((time.perf_counter() - t0) * 1e3)
            wire.append((2 + len(f"{left} {right}\r\n")) * byte_ms)
            if k % 10 == 0:
                t0 = time.perf_counter()
                board.set_speeds_ticks(drive_ticks, -drive_ticks)
                m.append((time.perf_counter() - t0) * 1e3)
    finally:
        board.set_speeds_ticks(0, 0)
    return {"e_ms_median": float(np.median(e)), "e_ms_p99": float(np.percentile(e, 99)),
            "e_wire_ms_median": float(np.median(wire)), "e_faster_than_wire": int(np.sum(np.array(e) < np.array(wire))),
            "m_ms_median": float(np.median(m)), "m_ms_p99": float(np.percentile(m, 99)), "baud": board.port.baudrate}
