"""The live host: the link to a robot (`hil.link`), the protocol's steps (HELLO and INFO,
arming, SET_GAINS, PING), the loop that feeds `HostCore` the frames as they arrive and
sends the COMMANDs, reconnects, the session file and the dialect probe of a robot that
does not answer.

Over 400 lines: the live loop, the handshake and reconnection read in the order a session
meets them.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import serial

from hil import protocol
from hil.host.core import HilInputError, HostCore, LinkFailure, end_session
from hil.link import Link, LinkError
from hil.session import SessionWriter
from hil.sniff import BAUDS, PROBE_TEXT, dialect_hint, looks_like
from twin.core.scenario import Scenario
from twin.core.sim import Result

#: how long a sink may work after each step of a HIL loop: within a 1 kHz telemetry
#: period beside the step itself
SINK_STEP_BUDGET_S = 2e-4


def layout_mismatch(robot_hash: int, info_bytes: int, firmware: str | None = None) -> str:
    """The one line for a robot of another layout: both hashes, which side is the older
    where docs/protocol.md's table of earlier layouts tells, and what to do."""
    mine = f"this host's {protocol.LAYOUT_HASH:#010x} ({protocol.Info.LAYOUT.size}-byte INFO)"
    theirs = f"layout hash {robot_hash:#010x} ({info_bytes}-byte INFO{f', firmware {firmware}' if firmware else ''})"
    earlier = protocol.EARLIER_LAYOUTS.get(robot_hash)
    if earlier is not None:
        return (f"the robot speaks an earlier protocol layout than this host: {theirs}, {earlier.lacked}, against "
                f"{mine}; reflash the robot with this version's firmware/core, or run the host of its version")
    return (f"the robot speaks another protocol layout: {theirs} against {mine}, neither in this host's table "
            "of earlier layouts, so the robot's is likely the newer: update this host, or reflash the robot "
            "with this version's firmware/core")


@dataclass
class _Watch:
    """The live loop's memory between frames: arming, lateness, stale commands."""

    period_s: float
    arm_pending: bool
    last_arm_sent: float = -1.0
    last_command_sent: float = -1.0
    last_rx: float | None = None
    late: bool = False
    stale_prev: int | None = None
    stale_rising: int = 0
    started: float = 0.0


@dataclass(frozen=True)
class HostOptions:
    port: str
    duration_s: float
    baudrate: int = 921600
    gains: tuple[float, float, float] | None = None
    passive: bool = False
    record: Path | None = None
    reconnect_s: float | None = None
    telemetry_timeout_s: float = 0.25
    handshake_timeout_s: float = 2.0
    shadow: bool = True
    meta: dict[str, Any] = field(default_factory=dict)


class Host:
    def __init__(self, scenario: Scenario, options: HostOptions, *, sinks=(), setpoints: Any = None,
                 on_event: Any = None) -> None:
        """`on_event`: called with each event's dict as it happens (`hil.host.events.EventLines`
        prints them), beside the session file, the sinks and the summary."""
        self.scenario = scenario
        self.opt = options
        self._raised: BaseException | None = None  # what ended the run, for the session's END
        self.sinks = list(sinks)
        for s in self.sinks:
            # a sink that can spread its work (the Rerun sink) runs at most this much of it
            # after each COMMAND is out, so that no flush holds the next frame back
            if hasattr(s, "step_budget_s"):
                s.step_budget_s = SINK_STEP_BUDGET_S
        self.on_event = on_event
        self.setpoints = setpoints
        self.events: list[dict[str, Any]] = []
        self.latency_s: list[float] = []
        self.late_warnings = 0
        self.reconnects = 0
        self._nonces: set[int] = set()  # this handshake's HELLOs'
        self.stale_infos = 0  # INFOs that answered an earlier HELLO, dropped
        self.link: Link | None = None
        self._old_stats: list = []  # of links closed by reconnects, for the summary
        self.session: SessionWriter | None = None
        self.core: HostCore | None = None
        self._perf0 = time.perf_counter()
        self._wall0 = time.time()
        #: the robot's own counters, as its last TELEMETRY reported them
        self.robot_counters: dict[str, int] = {}  # the robot's own, since its boot
        self.robot_session: dict[str, int] = {}  # what they rose by in this run

    # the session file and events -----------------------------------------------------

    def _event(self, kind: str, text: str, **extra) -> None:
        t = time.perf_counter()
        robot_t = run_t = None
        if self.core is not None and self.core.rows:
            robot_t = float(self.core.log["robot_time_s"][self.core.rows - 1])
            run_t = float(self.core.log["t"][self.core.rows - 1])
        e = {"kind": kind, "text": text, "host_time_s": t - self._perf0, "robot_time_s": robot_t,
             "run_time_s": run_t, **extra}
        self.events.append(e)
        if self.session is not None:
            self.session.event(t, e)
        if kind == "gap_end" and self.core is not None:
            self.core.new_link()  # written under the link's mark: the next frame is the new link's
        for s in self.sinks:  # HIL sinks take events too (twin.core.sim.Sink plus log_event)
            s.log_event(f"{kind}: {text}")
        if self.on_event is not None:
            self.on_event(e)

    def _sent(self, t: float, body: bytes) -> None:
        """Every frame as it goes out: to the session file, and to the core (the shadow
        follows the COMMAND the robot reports applying)."""
        if self.session is not None:
            self.session.tx(t, body)
        if self.core is not None:
            f = protocol.parse_body(body)
            if f is not None:
                self.core.on_sent(f.message, f.seq)

    def _open_link(self) -> Link:
        on_rx = None
        if self.session is not None:
            on_rx = lambda t, f: self.session.rx(t, f.body)  # noqa: E731
        try:
            return Link.open(self.opt.port, baudrate=self.opt.baudrate, on_receive=on_rx, on_send=self._sent)
        except LinkError as e:
            raise HilInputError(str(e)) from None

    # the protocol steps ------------------------------------------------------------

    def _await(self, kinds: tuple[type, ...], timeout_s: float) -> tuple[float, protocol.Frame] | None:
        link = self.link
        deadline = time.perf_counter() + timeout_s
        while True:
            left = deadline - time.perf_counter()
            if left <= 0:
                return None
            item = link.recv(timeout_s=left)
            if item is None:
                if not link.alive:
                    return None
                continue
            if isinstance(item[1].message, kinds):
                return item

    def _hello(self) -> None:
        """A HELLO with a nonce of its own, which the INFO answering it echoes."""
        nonce = int.from_bytes(os.urandom(4), "little")
        self._nonces.add(nonce)
        self.link.send(protocol.Hello(layout_hash=protocol.LAYOUT_HASH, nonce=nonce))

    def _await_info(self, timeout_s: float) -> protocol.Info | None:
        """The INFO answering one of this handshake's HELLOs, or one of another layout
        (whose nonce, if it has one, says nothing here). An INFO of an earlier HELLO, still
        on its way (a backlog from an earlier session), is dropped and counted."""
        deadline = time.perf_counter() + timeout_s
        while (left := deadline - time.perf_counter()) > 0:
            got = self._await((protocol.Info,), left)
            if got is None:
                return None
            info = got[1].message
            if info.layout_hash != protocol.LAYOUT_HASH or info.hello_nonce in self._nonces:
                return info
            self.stale_infos += 1
        return None

    def _handshake(self, *, sniff: bool = True) -> protocol.Info:
        self._nonces = set()
        for _ in range(3):
            self._hello()
            info = self._await_info(self.opt.handshake_timeout_s / 3)
            if info is not None:
                return self._checked_info(info)
            if not self.link.alive:
                break
        if self.link.alive:
            # a robot of an earlier layout drops this HELLO for its length: ask as it would
            self.link.write_raw(protocol.earlier_hello(0))
            info = self._await_info(0.3)
            if info is not None:
                return self._checked_info(info)
        seen = self.link.decoder.last_version_seen
        if seen is not None:
            raise HilInputError(f"the robot speaks protocol version {seen}; this host speaks "
                                f"version {protocol.PROTOCOL_VERSION}")
        foreign = self.link.decoder.last_foreign_info
        if foreign is not None:
            raise HilInputError(layout_mismatch(*foreign))
        why = f" ({self.link.error})" if self.link.error else ""
        silent = f"no answer to HELLO from {self.opt.port} within {self.opt.handshake_timeout_s:g} s{why}"
        if not sniff or self.opt.passive or not self.link.alive:
            raise LinkFailure(silent)
        hint, tried, info = self._sniff()
        if info is not None:  # a robot that answers late (still booting) at the baud asked for: go on
            return self._checked_info(info)
        if hint is not None:
            raise HilInputError(hint)
        raise LinkFailure(f"{silent}, nor to either dialect's probe at {', '.join(map(str, tried))} baud: check the "
                          "port, the cable and the robot's power")

    def _checked_info(self, info: protocol.Info) -> protocol.Info:
        if info.layout_hash != protocol.LAYOUT_HASH:
            raise HilInputError(layout_mismatch(info.layout_hash, protocol.Info.LAYOUT.size,
                                                f"{info.fw_major}.{info.fw_minor}.{info.fw_patch}"))
        return info

    def _sniff(self, wait_s: float = 0.3) -> tuple[str | None, list[int], protocol.Info | None]:
        """Before the host gives up on a silent robot: is it the other dialect, or ours at
        another baud? (hil.sniff). The hint (or None), the bauds tried, and the INFO of a
        robot that answered at the baud asked for after all (the handshake goes on)."""
        link, port = self.link, self.link.port
        first = port.baudrate
        tried = []
        for baud in (first, *(b for b in BAUDS if b != first)):
            try:
                port.baudrate = baud
            except (ValueError, OSError, serial.SerialException):
                continue
            tried.append(baud)
            link.head = bytearray()
            try:
                self._hello()
                got = self._await_info(wait_s)
                if got is not None:
                    if baud != first:
                        # a robot that was only late (booting) answers at the baud asked for
                        # too (and a pty at any): then that baud is right and the run goes on
                        port.baudrate = first
                        self._hello()
                        again = self._await_info(wait_s)
                        if again is None:
                            return (f"{self.opt.port} answers at {baud} baud, not {first}: give --baud {baud}",
                                    tried, None)
                        got = again
                    return None, tried, got
                link.write_raw(PROBE_TEXT)
            except LinkError:
                break
            time.sleep(wait_s)
            heard = link.head
            if heard is not None and looks_like(heard) == "ros_arduino_bridge":
                hint = dialect_hint("ros_arduino_bridge", self.opt.port, baud=None if baud == first else baud)
                return hint, tried, None
        return None, tried, None

    def _set_gains(self, kp: float, ki: float, kd: float) -> protocol.GainsAck:
        seq = self.link.send(protocol.SetGains(kp=kp, ki=ki, kd=kd))
        got = self._await((protocol.GainsAck,), 1.0)
        if got is None or got[1].message.acked_seq != seq:
            raise LinkFailure(f"the robot did not acknowledge SET_GAINS within 1 s (port {self.opt.port})")
        ack = got[1].message
        if ack.result != protocol.GAINS_OK:
            raise HilInputError(f"the robot rejected the gains kp={kp:g}, ki={ki:g}, kd={kd:g}")
        self.core.set_gains(kp=ack.kp, ki=ack.ki, kd=ack.kd)
        return ack

    def _ping(self, n: int) -> None:
        for _ in range(n):
            token = time.perf_counter_ns() // 1000
            self.link.send(protocol.Ping(token=token))
            got = self._await((protocol.Pong,), 0.5)
            if got is not None and got[1].message.token == token:
                self.link.rtt_s.append(got[0] - token * 1e-6)

    # the run -------------------------------------------------------------------------

    def run(self) -> Result:
        opt = self.opt
        if opt.record is not None:
            meta = {"format": 1, "protocol_version": protocol.PROTOCOL_VERSION, "layout_hash": protocol.LAYOUT_HASH,
                    "started_wall": self._wall0, "duration_s": opt.duration_s, "passive": opt.passive,
                    "shadow": opt.shadow, **opt.meta}
            self.session = SessionWriter(opt.record, meta=meta, t0=self._perf0)
        try:
            self.link = self._open_link()
            info = self._handshake()
            self.core = core = HostCore(self.scenario, info, duration_s=opt.duration_s, wall_t0=self._wall0,
                                        start_on_armed=not opt.passive, shadow=opt.shadow,
                                        setpoints=self.setpoints)
            if opt.gains is not None:
                self._set_gains(*opt.gains)
            self._ping(5)
            return core.drive(lambda: self._loop(core), sinks=self.sinks, wall0=self._perf0,
                              link=self._link_summary)
        except BaseException as e:
            self._raised = e
            raise
        finally:
            self._shutdown()

    def _loop(self, core: HostCore) -> None:
        """Frames in, commands out, until the run's duration or a failure: per frame, the
        link's housekeeping (`_watch`), the core's step, the COMMAND, the sinks."""
        opt = self.opt
        w = _Watch(period_s=1.0 / core.control_rate_hz, arm_pending=not opt.passive)
        self.link.mark(lambda: self._event("control_start", "the host loop takes over"))
        if w.arm_pending:
            self._send_arm(w)
        w.started = time.perf_counter()
        while True:
            dropped_before = self.link.decoder.stats.bytes_dropped
            item = self.link.recv(timeout_s=opt.telemetry_timeout_s)
            if item is None:
                self._silence(w, self.link.decoder.stats.bytes_dropped - dropped_before)
                continue
            t_rx, frame = item
            m = frame.message
            if isinstance(m, protocol.Pong):
                self.link.rtt_s.append(t_rx - m.token * 1e-6)
                continue
            if isinstance(m, protocol.Telemetry):
                self._watch(w, m, t_rx, core)
            out = core.on_frame(m, host_time_s=t_rx - self._perf0, seq=frame.seq)
            while core.clock_events:
                e = core.clock_events.pop(0)
                self._event(e.pop("kind"), e.pop("text"), previous_robot_time_s=e["previous_robot_time_s"])
            if core.failure is not None:
                self._event("error", core.failure)
                raise LinkFailure(f"{core.failure} (port {opt.port})")
            if out is HostCore.FINISHED:
                return
            if out is None:
                if w.arm_pending and isinstance(m, protocol.Telemetry) and time.perf_counter() - w.last_arm_sent > 0.05:
                    self._send_arm(w)  # the first one may have been lost
                continue
            if not opt.passive and (time.perf_counter() - w.last_command_sent >= w.period_s
                                    or not self.link.newer_waiting(protocol.Telemetry)):
                # a host behind answers only the newest TELEMETRY: the robot would apply the
                # older answers and their successor within one period, each for a tick or
                # none, where the shadow cannot tell which (docs/protocol.md, rule 6); but
                # never lets a period go by without a COMMAND, which would starve the
                # robot's watchdog while the host catches up
                flags = protocol.ENABLE | (protocol.ARM if w.arm_pending else 0)
                try:
                    self.link.send(protocol.Command(out[0], out[1], flags))
                except LinkError:
                    continue  # the next recv reports the port's fate
                w.last_command_sent = time.perf_counter()
                self.latency_s.append(time.perf_counter() - t_rx)
            core.publish(self.sinks)

    def _send_arm(self, w: _Watch) -> None:
        self.link.send(protocol.Command(0.0, 0.0, protocol.ENABLE | protocol.ARM))
        w.last_arm_sent = time.perf_counter()

    def _silence(self, w: _Watch, junk: int) -> None:
        """No frame within the telemetry timeout: reconnect (with --reconnect) or fail."""
        opt, link = self.opt, self.link
        if link.error:
            cause = f"the port went away ({link.error})"
        elif junk:
            cause = (f"no valid frame for {opt.telemetry_timeout_s * 1e3:.0f} ms, only garbage "
                     f"({junk} bytes dropped: wrong baud rate, or not this protocol?)")
        else:
            cause = f"no telemetry for {opt.telemetry_timeout_s * 1e3:.0f} ms"
        if not self._recover(cause):
            raise LinkFailure(f"{cause} on {opt.port}")
        w.arm_pending, w.last_rx, w.late = not opt.passive, None, False
        self._send_arm(w)

    def _watch(self, w: _Watch, m: protocol.Telemetry, t_rx: float, core: HostCore) -> None:
        """What a TELEMETRY frame says about the link and the robot, before the step."""
        if w.last_rx is not None and t_rx - w.last_rx > 3 * w.period_s:
            if not w.late:
                self.late_warnings += 1
                self._event("late_telemetry", f"telemetry late by {(t_rx - w.last_rx) * 1e3:.1f} ms "
                                       f"({(t_rx - w.last_rx) / w.period_s:.1f} periods)")
            w.late = True
        else:
            w.late = False
        w.last_rx = t_rx
        now = {"crc_failures": m.crc_failures, "overruns": m.overruns, "stale_commands": m.stale_commands}
        # HELLO resets none of the robot's counters (docs/protocol.md): this session's are
        # what they rose by over its frames (u16, wrapping; a fall by more than half the
        # range is a robot that restarted them, and counts from 0)
        for k, v in now.items():
            d = (v - self.robot_counters.get(k, v)) & 0xFFFF
            self.robot_session[k] = self.robot_session.get(k, 0) + (v if d >= 0x8000 else d)
        self.robot_counters = now
        if w.stale_prev is not None and m.stale_commands != w.stale_prev:
            w.stale_rising += 1
            if w.stale_rising >= 5 and not self.opt.passive:
                # our COMMANDs keep reading as old: the robot's window is off (a garbled
                # frame with a far-ahead seq got through); HELLO resets it. A passive host
                # sends no COMMANDs: the stale ones are another driver's, not its to fix
                self._hello()
                self._event("rehello", "the robot keeps rejecting commands as stale; sent HELLO")
                w.stale_rising = 0
        else:
            w.stale_rising = 0
        w.stale_prev = m.stale_commands
        opt = self.opt
        if m.status & protocol.STATUS_ARMED:
            w.arm_pending = False
        elif not opt.passive and core.started and not w.arm_pending:
            w.arm_pending = True
            self._event("watchdog", "watchdog tripped on the robot; re-arming" if m.status & protocol.STATUS_WATCHDOG
                        else "the robot reports itself disarmed; re-arming")
        if not core.started and not opt.passive and time.perf_counter() - w.started > opt.handshake_timeout_s:
            raise LinkFailure(f"the robot on {opt.port} did not arm within {opt.handshake_timeout_s:g} s")

    def _recover(self, cause: str) -> bool:
        """With --reconnect: reopen the port with backoff, handshake again. True if back."""
        if self.opt.reconnect_s is None:
            self._event("error", cause)
            return False
        self.link.mark(lambda: self._event(
            "gap_start", f"link lost: {cause}; reconnecting for up to {self.opt.reconnect_s:g} s"))
        t_lost = time.perf_counter()
        self._old_stats.append(self.link.stats())
        with contextlib.suppress(Exception):
            self.link.close()
        deadline = t_lost + self.opt.reconnect_s
        backoff = 0.05
        while time.perf_counter() < deadline:
            time.sleep(min(backoff, max(0.0, deadline - time.perf_counter())))
            backoff = min(1.0, backoff * 2)
            try:
                self.link = self._open_link()
            except HilInputError:
                continue
            try:
                self._handshake(sniff=False)
                if self.opt.gains is not None:
                    # a robot that rebooted runs its boot gains again: the run's go again
                    self._set_gains(*self.opt.gains)
            except (LinkFailure, LinkError, HilInputError):
                self._old_stats.append(self.link.stats())
                self.link.close()
                continue
            self.reconnects += 1
            self._ping(3)  # the round trip of the new link, not only the first one's
            # never act on telemetry from before the gap
            self.link.mark(lambda: self._event("gap_end", f"link restored after {time.perf_counter() - t_lost:.2f} s"))
            return True
        self._event("error", f"{cause}; not restored within {self.opt.reconnect_s:g} s")
        return False

    def _shutdown(self) -> None:
        link = self.link
        if link is not None:
            if link.alive and not self.opt.passive:
                with contextlib.suppress(LinkError):
                    link.send(protocol.Command(0.0, 0.0, 0))  # stop and disarm before letting go
            link.close()
        if self.session is not None:
            end_session(self.session, self._raised)  # after the stop above

    def _link_summary(self) -> dict[str, Any]:
        all_stats = [*self._old_stats, self.link.stats()]

        def total(name: str) -> int:
            return sum(getattr(st, name) for st in all_stats)

        lat = sorted(x * 1e3 for x in self.latency_s)
        rtt = sorted(x * 1e3 for x in self.link.rtt_s)
        return {
            "port": self.opt.port,
            **{k: total(k) for k in ("frames_received", "frames_sent", "crc_failures", "resyncs", "seq_gaps",
                                     "bytes_dropped", "queue_dropped")},
            "rtt_ms_median": statistics.median(rtt) if rtt else None,
            "latency_ms_median": statistics.median(lat) if lat else None,
            "latency_ms_p99": lat[min(len(lat) - 1, int(0.99 * len(lat)))] if lat else None,
            "late_warnings": self.late_warnings, "reconnects": self.reconnects, "stale_infos": self.stale_infos,
            "robot": dict(self.robot_session),  # the robot's own TELEMETRY counters, this run's
            "robot_since_boot": dict(self.robot_counters),
            "events": list(self.events),  # each: kind, text, host_time_s, robot_time_s
            "event_counts": {k: sum(1 for e in self.events if e["kind"] == k)
                             for k in sorted({e["kind"] for e in self.events})},
            "rx_seq_last": self.link.rx_seq.last_in,
            "control_rate_hz": self.core.control_rate_hz if self.core else None,
        }
