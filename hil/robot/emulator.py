"""The robot behind a serial port: the twin's firmware and MuJoCo model, against the wall clock.

    emu = Emulator(load_scenario("hypotrochoid"), EmulatorOptions(speed=5.0))
    print("PORT", emu.port.path)            # a new pseudo-terminal, or the --port device
    emu.run()                                # until SIGINT/SIGTERM, --duration or --close-at

What it is: `twin.core.plant.Plant` (the same firmware object and physics as `twin sim`)
stepped one firmware period at a time, paced so that robot time runs `speed` times the
wall clock, speaking `hil.protocol` on a raw file descriptor. Per tick, in the order a
firmware's main loop would: received bytes are decoded and acted on (the UART
interrupt's work), the plant ticks (encoder sample, PIDs, physics), and on telemetry
ticks a TELEMETRY frame with that tick's sample goes out. Between ticks it waits in
`select` on the port, so a PING is answered within the tick.

The firmware's rules (docs/protocol.md): a COMMAND is applied only if its sequence number
is newer than the last applied one (HELLO starts a new session and resets that); only
such COMMANDs feed the watchdog; on expiry the wheels brake and the robot stays
disarmed until a COMMAND carries ARM. Telemetry streams from the first HELLO.

The port: with no path, a new pty pair whose slave end the emulator also holds open, so
a host may close and reopen it freely. With a path (one end of a `socat` pair), the
device is opened raw; if it goes away the emulator keeps its physical state (the
watchdog brakes the wheels), and reopens the same path when it comes back.

Faults for testing act on the port's byte stream, behind it (`hil.faults.FaultyPort`,
in the manner of pyserial's spy:// handler): drop and corrupt (fractions of frames,
each way, seeded), latency and jitter, and silence, close and garbage some seconds after
the robot was first armed (the run's own clock, like the scenario's disturbances). The
emulator's framing and firmware never see them; what was injected is counted in
`injected`, frame by frame. Two faults are the robot's own, not the line's, on the same
clock: `reboot_at_s` (the firmware restarts: its clock and encoder counters from 0,
disarmed, silent until a HELLO, while the robot stays where it is) and `clock_jump_at_s`
(its clock jumps by `clock_jump_s`, forward or back, and runs on from there).

A frame the port refuses (its buffer full: nobody reads) is an overrun, reported in
TELEMETRY, while a host is there; when the host has said nothing for a watchdog period
(it closed the port, or never opened it) it is counted apart, in
`injected.unread_while_no_host`: telemetry nobody was listening for is not lost to anyone.

Over 400 lines: one class, its loop, input and output read in the order a tick runs them.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import math
import os
import select
import signal
import sys
import time
import tty
from dataclasses import dataclass, replace

import numpy as np

from hil import protocol
from hil.faults import Faults, FaultyPort, Injected, PortClosed, PortGone
from twin.core.config import divides, resolve
from twin.core.model import load_robot
from twin.core.plant import Plant
from twin.core.scenario import Scenario
from twin.errors import ScenarioError
from twin.firmwares import make_firmware
from twin.firmwares.dspic_config import wrap_i32

__all__ = ["Emulator", "EmulatorOptions", "Injected", "PortClosed", "PortGone", "RawPort", "wire_status"]

FIRMWARE_VERSION = (0, 7, 0)  # firmware/core/fw.h's: 0.7, the command ticks and HELLO's nonce




class RawPort:
    """A raw, non-blocking byte port on a file descriptor: a pty master or a device."""

    def __init__(self, path: str | None = None) -> None:
        self.device_path = path
        self._slave: int | None = None
        if path is None:
            master, slave = os.openpty()
            tty.setraw(slave)
            self._slave = slave  # held open: the host may close and reopen the other end
            self.fd = master
            self.path = os.ttyname(slave)
        else:
            self.fd = self._open(path)
            self.path = path
        os.set_blocking(self.fd, False)

    @staticmethod
    def _open(path: str) -> int:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            # the lock pyserial's exclusive=True takes, and twin hil holds: a port another
            # program has open that way is refused, not read from under it
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OSError(errno.EBUSY, "another program holds it exclusively (a running twin hil?)") from None
        except OSError:  # a file that takes no lock (some FIFOs, sockets): nothing to honour
            pass
        with contextlib.suppress(OSError):  # not a terminal (a FIFO, a socket): raw already
            tty.setraw(fd)
        return fd

    def read(self) -> bytes:
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            return b""
        except OSError as e:
            raise PortGone(e.strerror) from None
        if not data and self.device_path is not None:
            raise PortGone("end of file")
        return data

    def write(self, data: bytes) -> bool:
        """False when the output buffer is full (nobody reading): the frame is lost."""
        try:
            n = os.write(self.fd, data)
        except BlockingIOError:
            return False
        except OSError as e:
            if e.errno in (errno.EIO, errno.ENXIO, errno.EBADF, errno.EPIPE):
                raise PortGone(e.strerror) from None
            raise
        return n == len(data)

    def reopen(self) -> bool:
        """Try the same path again (device ports only); True when it is back."""
        assert self.device_path is not None
        with contextlib.suppress(OSError):
            os.close(self.fd)
        try:
            self.fd = self._open(self.device_path)
        except OSError:
            self.fd = -1
            return False
        os.set_blocking(self.fd, False)
        return True

    def close(self) -> None:
        for fd in (self.fd, self._slave):
            if fd is not None and fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.fd = -1


@dataclass(frozen=True)
class EmulatorOptions:
    speed: float = 1.0
    telemetry_rate_hz: float | None = None  # default: the scenario's control rate
    firmware_rate_hz: float | None = None
    watchdog_s: float | None = None
    duration_s: float | None = None  # robot time to run; None: until stopped
    drop: float = 0.0
    corrupt: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0  # extra delay of each outgoing frame, uniform in [0, jitter]; order kept
    silent_at_s: float | None = None
    close_at_s: float | None = None
    garbage_at_s: float | None = None  # from then on, random bytes instead of frames
    reboot_at_s: float | None = None  # the firmware restarts (clock and counters from 0), once
    clock_jump_at_s: float | None = None  # the robot's clock jumps by clock_jump_s, once
    clock_jump_s: float = 0.0
    seed: int = 0


@dataclass
class _Counters:
    crc_failures: int = 0
    overruns: int = 0
    stale: int = 0
    rejected: bool = False


class Emulator:
    def __init__(self, scenario: Scenario, options: EmulatorOptions, *, port: RawPort | None = None) -> None:
        if not (math.isfinite(options.speed) and options.speed > 0):
            raise ScenarioError(f" must be > 0, got {options.speed:g}", arg="speed")
        for name in ("drop", "corrupt"):
            v = getattr(options, name)
            if not 0.0 <= v <= 1.0:
                raise ScenarioError(f" must be a fraction in [0, 1], got {v:g}", arg=name)
        self.scenario = sc = scenario
        self.options = opt = options
        self.robot = load_robot(sc.model, timestep_s=sc.physics_timestep_s)
        num = self.robot.numerics
        over = {k: v for k, v in (("rate_hz", opt.firmware_rate_hz), ("watchdog_s", opt.watchdog_s)) if v}
        cfg = resolve(sc, self.robot, control_rate_hz=opt.telemetry_rate_hz, firmware_overrides=over)
        fw_rate, tel_rate = cfg.firmware_rate_hz, cfg.control_rate_hz
        every = divides(fw_rate, tel_rate)
        if every is None:
            raise ValueError(f"the telemetry rate must divide the firmware rate, got {tel_rate:g} Hz "
                             f"for {fw_rate:g} Hz")
        self.config = cfg
        self.firmware = make_firmware(cfg.firmware)
        c = self.firmware.config
        self._boot_gains = (c.kp, c.ki, c.kd)  # what a reboot brings back: SET_GAINS lives in RAM
        self.plant = Plant(self.robot, self.firmware, seed=sc.seed)
        self.telemetry_rate_hz = tel_rate
        self.ticks_per_telemetry = every
        self.wheel_limit = num["wheel_speed_max_rad_s"]
        self.rng = np.random.default_rng(opt.seed)
        # the faults act on the byte stream, behind the port: the emulator's framing and
        # firmware never see them (hil.faults)
        faults = Faults(drop=opt.drop, corrupt=opt.corrupt, latency_ms=opt.latency_ms, jitter_ms=opt.jitter_ms,
                        silent_at_s=opt.silent_at_s, close_at_s=opt.close_at_s, garbage_at_s=opt.garbage_at_s)
        self.port = FaultyPort(port if port is not None else RawPort(), faults, rng=self.rng,
                               clock=self._armed_for_s, label=_seq_of)
        self.decoder = protocol.Decoder()
        self.seq = protocol.SeqCounter()
        self.rx_seq = protocol.SeqCounter()  # the host's frames: gaps are frames lost on the way in
        self.counters = _Counters()
        self.streaming = False
        self.last_cmd_seq: int | None = None
        self.ticks = 0  # PID ticks run, as the C core's fw->ticks
        self.command_tick = 0  # ticks at the last applied COMMAND (TELEMETRY's command_ticks)
        self.previous_ticks = 0  # ticks the COMMAND before it ran (previous_command_ticks)
        self.armed_at_s: float | None = None
        self._was_armed = False
        self._stop = False
        self.stopped_by: int | None = None
        self.t = 0.0
        self.port_gone_at: float | None = None
        #: the robot's clock is the run's plus this (a reboot or a clock jump moves it)
        self.clock_offset_s = 0.0
        self._count_base = (0, 0)  # the plant's counts at a reboot: the counters restart there
        self._rebooted = self._jumped = False
        self._last_rx_t: float | None = None  # when the host last said anything
        self.plant.reset(sc.x0_m, sc.y0_m, sc.theta0_rad)

    # the loop --------------------------------------------------------------------------

    def stop(self, signum: int | None = None, _frame=None) -> None:
        """Stop at the next loop turn; `signum` (a signal handler's) is kept for the exit
        code: 130 after Ctrl-C, 143 after SIGTERM, as every command of twin has."""
        self._stop = True
        self.stopped_by = signum

    @property
    def injected(self) -> Injected:
        """What the port's faults did (hil.faults), with the TELEMETRY frames this made."""
        return self.port.injected

    def _armed_for_s(self) -> float | None:
        """Seconds since the first arming, on the robot's clock, or None before: the
        faults' clock (faults are for runs)."""
        return None if self.armed_at_s is None else self.t - self.armed_at_s

    def run(self) -> Injected:
        opt = self.options
        dt = self.firmware.config.period_s
        wall_per_tick = dt / opt.speed
        start = time.perf_counter()
        k = 0
        while not self._stop:
            t = self.t = k * dt
            if opt.duration_s is not None and t >= opt.duration_s:
                break
            self._service_port(t)
            if self._stop:
                break
            self.tick(t, k)
            self._flush_delayed()
            k += 1
            target = start + k * wall_per_tick
            while True:
                wait = target - time.perf_counter()
                if wait <= 0:
                    break
                if self.port.fd >= 0 and self.port_gone_at is None:
                    ready, _, _ = select.select([self.port.fd], [], [], wait)
                    if ready:
                        self._service_port(self.t)
                else:
                    time.sleep(wait)
        # the motors stop before the port closes, as a firmware's shutdown would
        self.firmware.command(0.0, 0.0, now_s=self.t, enable=False)
        self.port.close()
        return self.port.injected

    def tick(self, t: float, k: int) -> None:
        """The robot's k-th PID tick, at t: the firmware and the plant, the faults due, and
        TELEMETRY on telemetry ticks, right after the tick (rule 5)."""
        self.plant.tick()
        self.ticks += 1
        self._log_transitions(t)
        self._robot_faults(t)
        if self.streaming and k % self.ticks_per_telemetry == 0 and self.port_gone_at is None:
            self._send_telemetry(t)

    def _log_transitions(self, t: float) -> None:
        """One stderr line when the motors arm or stop, and why: a robot's serial console."""
        fw = self.firmware
        if fw.armed != self._was_armed:
            self._was_armed = fw.armed
            if fw.armed:
                why = "armed"
            elif fw.watchdog_tripped:
                last = fw.last_command_s if fw.last_command_s is not None else float("nan")
                why = f"watchdog: motors stopped, last valid command at {last:.3f} s"
            else:
                why = "disarmed by the host"
            print(f"emulator: t={t:.3f} s {why}", file=sys.stderr, flush=True)

    def _robot_faults(self, t: float) -> None:
        """A reboot or a clock jump, when its time since the first arming has come."""
        opt, since = self.options, self._armed_for_s()
        if since is None:
            return
        if opt.reboot_at_s is not None and not self._rebooted and since >= opt.reboot_at_s:
            self._rebooted = True
            fw = self.firmware
            # the encoders' hardware counters restart with the chip; the wheels are where they were
            self._count_base = (fw.counts[0], fw.counts[1])  # the firmware holds the plant's own counts
            fw.reset()
            fw.set_gains(*self._boot_gains)  # as the C core's fw_init: gains set over the link do not survive
            self.clock_offset_s = -t
            self.streaming = False  # a fresh firmware streams from the first HELLO
            self.last_cmd_seq = None
            self.counters = _Counters()
            self.seq = protocol.SeqCounter()
            self.decoder = protocol.Decoder()
            self._was_armed = False
            print(f"emulator: t={t:.3f} s rebooted: clock and encoder counters restart at 0", file=sys.stderr,
                  flush=True)
        if opt.clock_jump_at_s is not None and not self._jumped and since >= opt.clock_jump_at_s:
            self._jumped = True
            self.clock_offset_s += opt.clock_jump_s
            print(f"emulator: t={t:.3f} s the clock jumps by {opt.clock_jump_s:+g} s", file=sys.stderr, flush=True)

    def robot_time_us(self, t: float) -> int:
        """The robot's clock at run time t, in whole us (never below 0: a u64 on the wire)."""
        return max(0, round((t + self.clock_offset_s) * 1e6))

    # input ---------------------------------------------------------------------------

    def _service_port(self, t: float) -> None:
        if self.port_gone_at is not None:
            if self.port.device_path is not None and self.port.reopen():
                self.port_gone_at = None
                self.decoder = protocol.Decoder()
                self.streaming = False  # the host says HELLO again
            return
        try:
            data = self.port.read()
        except PortGone as e:
            self._lost(t, final=isinstance(e, PortClosed))
            return
        if not data:
            return
        st = self.decoder.stats
        # every frame refused, for any reason the protocol document lists (docs/protocol.md)
        before = st.crc_failures + st.cobs_errors + st.bad_length + st.oversize + st.version_mismatch + st.unknown_type
        for frame in self.decoder.feed(data):
            self._handle(frame, t)
        self.counters.crc_failures += (st.crc_failures + st.cobs_errors + st.bad_length + st.oversize
                                       + st.version_mismatch + st.unknown_type - before)

    def _lost(self, t: float, *, final: bool = False) -> None:
        self.port_gone_at = t
        if final or self.port.device_path is None:
            self._stop = True  # our own pty cannot vanish, nor comes back a closed port

    def _handle(self, frame: protocol.Frame, t: float) -> None:
        self.rx_seq.saw(frame.seq)
        self._last_rx_t = t
        m = frame.message
        if isinstance(m, protocol.Hello):
            self.streaming = True
            self.last_cmd_seq = None  # a new session numbers its commands afresh
            c = self.firmware.config
            self._send(protocol.Info(layout_hash=protocol.LAYOUT_HASH, fw_major=FIRMWARE_VERSION[0],
                                     fw_minor=FIRMWARE_VERSION[1], fw_patch=FIRMWARE_VERSION[2],
                                     encoder_cpr=c.encoder_cpr,
                              firmware_rate_hz=round(c.rate_hz), telemetry_rate_hz=round(self.telemetry_rate_hz),
                              watchdog_ms=round(c.watchdog_s * 1e3), kp=c.kp, ki=c.ki, kd=c.kd,
                              wheel_limit_rad_s=self.wheel_limit, supply_voltage_v=c.supply_voltage_v,
                              hello_nonce=m.nonce))
        elif isinstance(m, protocol.Command):
            if not protocol.seq_newer(frame.seq, self.last_cmd_seq):
                self.counters.stale += 1
                return
            self.previous_ticks = 0 if self.last_cmd_seq is None else self.ticks - self.command_tick
            self.last_cmd_seq = frame.seq
            self.command_tick = self.ticks
            wl, wr = m.w_left, m.w_right
            if not (math.isfinite(wl) and math.isfinite(wr)):
                self.counters.rejected = True
                wl = wr = 0.0
            lim = self.wheel_limit
            if abs(wl) > lim or abs(wr) > lim:
                self.counters.rejected = True
                wl, wr = max(-lim, min(lim, wl)), max(-lim, min(lim, wr))
            arm = bool(m.flags & protocol.ARM)
            if arm and self.armed_at_s is None:
                self.armed_at_s = t
                # the scenario's disturbances run on the session's clock, from the first arming
                self.plant.schedule([replace(d, start_s=d.start_s + t) for d in self.scenario.disturbances])
            self.firmware.command(wl, wr, now_s=t, arm=arm, enable=bool(m.flags & protocol.ENABLE))
        elif isinstance(m, protocol.SetGains):
            ok = all(math.isfinite(g) and g >= 0 for g in (m.kp, m.ki, m.kd))
            if ok:
                self.firmware.set_gains(m.kp, m.ki, m.kd)
            c = self.firmware.config
            result = protocol.GAINS_OK if ok else protocol.GAINS_REJECTED
            self._send(protocol.GainsAck(acked_seq=frame.seq, result=result,
                                  kp=c.kp, ki=c.ki, kd=c.kd))
        elif isinstance(m, protocol.Ping):
            self._send(protocol.Pong(token=m.token, robot_time_us=self.robot_time_us(t)))

    # output --------------------------------------------------------------------------

    def _send(self, message: protocol.Message) -> None:
        if self.port_gone_at is not None:
            return
        self._out(protocol.encode(message, self.seq.take()))

    def _out(self, wire: bytes) -> None:
        """Every frame out, to the port (whose faults act on it there)."""
        self._write(wire)

    def _write(self, wire: bytes) -> None:
        try:
            ok = self.port.write(wire)
        except PortGone:
            self._lost(self.t)
            return
        if not ok:
            self._refused(1)

    def host_present(self) -> bool:
        """Whether a host is there to read: it said something within a watchdog period,
        the firmware's own measure of a host gone quiet."""
        last = self._last_rx_t
        return last is not None and self.t - last <= self.firmware.config.watchdog_s

    def _refused(self, n: int) -> None:
        """n frames the port's full buffer refused: overruns if a host is there, else unread."""
        if self.host_present():
            self._overrun(n)
        else:
            self.port.injected.unread_while_no_host += n

    def _overrun(self, n: int) -> None:
        """n frames lost while a host was there to read them: TELEMETRY's overruns."""
        self.counters.overruns += n
        self.port.injected.overruns += n

    def _send_telemetry(self, t: float) -> None:
        fw, c = self.firmware, self.counters
        status = wire_status(fw) | (protocol.STATUS_COMMAND_REJECTED if c.rejected else 0)
        c.rejected = False
        msg = protocol.Telemetry(
            robot_time_us=self.robot_time_us(t), counts_left=wrap_i32(fw.counts[0] - self._count_base[0]),
            counts_right=wrap_i32(fw.counts[1] - self._count_base[1]),
            w_left=fw.measured_rad_s[0], w_right=fw.measured_rad_s[1], duty_left=fw.duty[0], duty_right=fw.duty[1],
            last_command_seq=self.last_cmd_seq or 0, status=status, crc_failures=c.crc_failures & 0xFFFF,
            overruns=c.overruns & 0xFFFF, stale_commands=c.stale & 0xFFFF,
            command_ticks=0 if self.last_cmd_seq is None else min(self.ticks - self.command_tick, 0xFFFF),
            previous_command_ticks=0 if self.last_cmd_seq is None else min(self.previous_ticks, 0xFFFF),
        )
        self.port.injected.telemetry_sent += 1
        self._out(protocol.encode(msg, self.seq.take()))

    def _flush_delayed(self) -> None:
        if self.port.waiting:
            try:
                lost = self.port.poll()
            except PortGone:
                self._lost(self.t)
                return
            if lost:
                self._refused(lost)


def wire_status(fw) -> int:
    """The firmware's state as TELEMETRY's status bits: the firmware reports, the wire maps."""
    return ((protocol.STATUS_ARMED if fw.armed else 0) | (protocol.STATUS_WATCHDOG if fw.watchdog_tripped else 0)
            | (protocol.STATUS_SAT_LEFT if fw.saturated[0] else 0)
            | (protocol.STATUS_SAT_RIGHT if fw.saturated[1] else 0))


def _seq_of(wire: bytes) -> int | None:
    """The sequence number of an encoded frame: how a fault names the frame it dropped."""
    from cobs import cobs

    try:
        return protocol.HEADER.unpack_from(cobs.decode(wire.strip(b"\x00")))[2]
    except (cobs.DecodeError, ValueError, IndexError):
        return None



def install_signal_handlers(emu: Emulator) -> None:
    signal.signal(signal.SIGTERM, emu.stop)
    signal.signal(signal.SIGINT, emu.stop)
