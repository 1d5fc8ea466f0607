"""The PC side of the paper (its Figure 2): the Lyapunov law on the host, the PIDs on the robot.

    host = Host(scenario, HostOptions(port="/dev/ttyUSB0", duration_s=150, record=Path("s.twinsession")))
    result = host.run()                      # metrics like twin sim's, plus link statistics

Per TELEMETRY frame (one per control period): odometry from the encoder counts since the
last frame, the reference at the robot's own timestamp, the law, saturation and inverse
kinematics (`controllers.tracking.tracking_step`, the function `twin sim` calls), and a
COMMAND back. The reference clock is the robot's: trajectory time 0 is the first frame
that reports the robot armed, so a robot (or an emulator at `--speed N`) running fast or
slow is followed, not fought.

`HostCore` is that computation with no I/O; the live `Host` feeds it frames as they
arrive and `twin replay` feeds it the frames of a session file, which is why a replay
reproduces the live run's numbers. Beside the law, the core keeps two twins:
- the mirror: a MuJoCo model whose chassis pose is the robot's odometry and whose wheel
  angles are its encoder counts, forwarded kinematically (no physics), logged to Rerun
  on the same entity paths as `twin sim`;
- the shadow: a physics twin (`twin.plant.Plant`) fed the same setpoints at the same
  robot times; its predicted wheel speeds and pose beside the measured ones, and their
  difference, show where the robot stops behaving like its model.

The log has `twin.sim.COLUMNS` (with x, y, theta the odometry pose, since a real robot's
true pose is unknown to the PC; the `*_true` wheel speeds hold the measured ones) plus
`HIL_COLUMNS`.
"""

from __future__ import annotations

import contextlib
import math
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import mujoco
import numpy as np

from controllers.tracking import TrackingState, tracking_step
from twin.errors import TwinError
from twin.firmware import Firmware, FirmwareConfig
from twin.metrics import compute_metrics
from twin.model import load_robot
from twin.plant import Plant
from twin.scenario import Scenario
from twin.sim import COLUMNS, Result, tracking_params

from . import protocol as P
from .link import Link, LinkError
from .session import SessionWriter

HIL_EXTRA = (
    "robot_time_s", "wall_time_s", "status",
    "x_shadow", "y_shadow", "theta_shadow", "wL_shadow", "wR_shadow", "div_pos", "div_wL", "div_wR",
)
HIL_COLUMNS = COLUMNS + HIL_EXTRA


class HilInputError(TwinError):
    """A bad port, a busy port, a robot that speaks another protocol: exit 2."""


class LinkFailure(TwinError):
    """The link failed during a run (silence, a vanished port): exit 1."""

    exit_code = 1


def _wrap_delta(a: int, b: int) -> int:
    """a - b for wrapping i32 encoder counters."""
    return ((a - b + 2**31) % 2**32) - 2**31


class HostCore:
    """The host's computation, frame by frame. Duck-types `twin.sim.Simulation` for the
    Rerun sink and `compute_metrics` (scenario, robot, model, data, log, rows, rates)."""

    FINISHED = object()

    def __init__(self, scenario: Scenario, info: P.Info, *, duration_s: float, wall_t0: float = 0.0,
                 start_on_armed: bool = True, shadow: bool = True) -> None:
        self.scenario = sc = scenario
        self.info = info
        self.duration_s = duration_s
        self.wall_t0 = wall_t0
        self.start_on_armed = start_on_armed
        self.robot = load_robot(sc.model, timestep_s=sc.physics_timestep_s)
        self.model, self.data = self.robot.model, self.robot.data
        self.robot.reset(sc.x0_m, sc.y0_m, sc.theta0_rad)
        num = self.robot.numerics
        self.control_rate_hz = float(info.telemetry_rate_hz)
        self.firmware_rate_hz = float(info.firmware_rate_hz)
        self.timestep_s = float(self.model.opt.timestep)
        self.supply_v = num["supply_voltage_v"]
        self.cpr = info.encoder_cpr
        self.tracking = tracking_params(self.robot, sc)
        self.firmware = SimpleNamespace(config=SimpleNamespace(kp=info.kp, ki=info.ki, kd=info.kd))
        self.timelines = (("robot_time", "robot_time_s", "duration"), ("wall_time", "wall_time_s", "timestamp"))
        n = math.ceil(duration_s * self.control_rate_hz) + 2
        self.table = np.full((n, len(HIL_COLUMNS)), np.nan)
        self.log = {c: self.table[:, i] for i, c in enumerate(HIL_COLUMNS)}
        self.rows = 0
        self.t0_us: int | None = None
        self._counts_prev = (0, 0)
        self.state = TrackingState(sc.x0_m, sc.y0_m, sc.theta0_rad)
        self.shadow: Plant | None = None
        if shadow:
            srobot = load_robot(sc.model, timestep_s=sc.physics_timestep_s)
            cfg = FirmwareConfig(encoder_cpr=info.encoder_cpr, rate_hz=float(info.firmware_rate_hz),
                                 supply_voltage_v=self.supply_v, watchdog_s=max(info.watchdog_ms, 1) / 1e3,
                                 kp=info.kp, ki=info.ki, kd=info.kd)
            self.shadow = Plant(srobot, Firmware(cfg), seed=sc.seed)
            self.shadow.reset(sc.x0_m, sc.y0_m, sc.theta0_rad)
            self._shadow_ticks = 0
        q = self.robot
        self._q0 = q.chassis_qpos
        self._ql, self._qr = q.left.qpos, q.right.qpos

    def set_gains(self, kp: float, ki: float, kd: float) -> None:
        """The robot acknowledged new gains: the shadow's firmware takes them too."""
        self.firmware.config = SimpleNamespace(kp=kp, ki=ki, kd=kd)
        if self.shadow is not None:
            self.shadow.firmware.set_gains(kp, ki, kd)

    def on_telemetry(self, tel: P.Telemetry, *, host_time_s: float) -> tuple[float, float] | object | None:
        """One frame: (w_left, w_right) to send, None before the run starts, or FINISHED."""
        if self.t0_us is None:
            if self.start_on_armed and not tel.status & P.STATUS_ARMED:
                return None
            self.t0_us = tel.robot_time_us
            self._counts_prev = (tel.counts_left, tel.counts_right)
        t = (tel.robot_time_us - self.t0_us) * 1e-6
        if t > self.duration_s + 0.5 / self.control_rate_hz or self.rows >= len(self.table):
            return self.FINISHED
        k = 2.0 * math.pi / self.cpr
        dl = _wrap_delta(tel.counts_left, self._counts_prev[0]) * k
        dr = _wrap_delta(tel.counts_right, self._counts_prev[1]) * k
        self._counts_prev = (tel.counts_left, tel.counts_right)
        ref = self.scenario.trajectory.sample(t, unwrap=False)
        sp, self.state = tracking_step(ref, dl, dr, self.state, self.tracking)
        st, law = self.state, sp.law
        self._mirror(st.x, st.y, st.theta, tel.counts_left * k, tel.counts_right * k)
        shadow = self._advance_shadow(t, sp.w_left, sp.w_right)
        sx, sy, sth, swl, swr = shadow
        self.table[self.rows] = (
            t, ref.x, ref.y, ref.theta, st.x, st.y, st.theta, st.x, st.y, st.theta,
            math.nan, math.nan, math.nan, math.nan, math.nan, law.X1, law.X2, law.X3, law.V, law.Vdot,
            law.v1_raw, law.omega1_raw, law.v1, law.omega1, float(law.held), sp.wheel_scale,
            sp.w_left, sp.w_right, tel.w_left, tel.w_right, tel.w_left, tel.w_right,
            tel.duty_left, tel.duty_right, tel.duty_left * self.supply_v, tel.duty_right * self.supply_v,
            math.nan, math.nan,
            tel.robot_time_us * 1e-6, self.wall_t0 + host_time_s, float(tel.status),
            sx, sy, sth, swl, swr, math.hypot(sx - st.x, sy - st.y), swl - tel.w_left, swr - tel.w_right,
        )
        self.rows += 1
        return sp.w_left, sp.w_right

    def _mirror(self, x: float, y: float, theta: float, ql: float, qr: float) -> None:
        qp = self.data.qpos
        q0 = self._q0
        qp[q0], qp[q0 + 1] = x, y
        qp[q0 + 3], qp[q0 + 4], qp[q0 + 5], qp[q0 + 6] = math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)
        qp[self._ql], qp[self._qr] = ql, qr
        mujoco.mj_kinematics(self.model, self.data)

    def _advance_shadow(self, t: float, wl: float, wr: float) -> tuple[float, float, float, float, float]:
        """Step the shadow to the robot's sample at t, then give it the new setpoints as
        the robot gets them: its tick at t ran with the old ones (the TELEMETRY of t goes
        out after that tick), and a COMMAND answering it takes effect from the next."""
        sh = self.shadow
        if sh is None:
            return (math.nan,) * 5
        dt = 1.0 / sh.firmware_rate_hz
        while self._shadow_ticks * dt < t - 1e-9:
            sh.tick(self._shadow_ticks * dt)
            self._shadow_ticks += 1
        sx, sy, sth = sh.true_pose()  # the state the robot's encoders sampled at t
        if self._shadow_ticks * dt < t + 1e-9:  # the robot's tick at t
            sh.tick(self._shadow_ticks * dt)
            self._shadow_ticks += 1
        fw = sh.firmware
        swl, swr = fw.measured_rad_s  # from that tick's sample, as the TELEMETRY's
        fw.command(wl, wr, now_s=t)
        return sx, sy, sth, swl, swr

    def result(self, *, wall_time_s: float) -> Result:
        metrics = compute_metrics(self, wall_time_s=wall_time_s)
        n = self.rows
        if n and self.shadow is not None:
            metrics["shadow"] = {
                "position_divergence_final_m": float(self.log["div_pos"][n - 1]),
                "position_divergence_max_m": float(np.nanmax(self.log["div_pos"][:n])),
                "wheel_speed_divergence_rms_rad_s": float(np.sqrt(np.nanmean(
                    np.concatenate([self.log["div_wL"][:n], self.log["div_wR"][:n]]) ** 2))),
            }
        return Result(self.scenario, self.log, metrics, wall_time_s)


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
    def __init__(self, scenario: Scenario, options: HostOptions, *, sinks=()) -> None:
        self.scenario = scenario
        self.opt = options
        self.sinks = list(sinks)
        self.events: list[dict[str, Any]] = []
        self.latency_s: list[float] = []
        self.late_warnings = 0
        self.reconnects = 0
        self.link: Link | None = None
        self._old_stats: list = []  # of links closed by reconnects, for the summary
        self.session: SessionWriter | None = None
        self.core: HostCore | None = None
        self._perf0 = time.perf_counter()
        self._wall0 = time.time()

    # the session file and events -----------------------------------------------------

    def _event(self, kind: str, text: str, **extra) -> None:
        t = time.perf_counter()
        e = {"kind": kind, "text": text, "host_time_s": t - self._perf0, **extra}
        self.events.append(e)
        if self.session is not None:
            self.session.event(t, e)
        for s in self.sinks:
            if hasattr(s, "log_event"):
                s.log_event(f"{kind}: {text}")

    def _open_link(self) -> Link:
        on_rx = on_tx = None
        if self.session is not None:
            on_rx = lambda t, f: self.session.rx(t, f.body)  # noqa: E731
            on_tx = self.session.tx
        try:
            return Link.open(self.opt.port, baudrate=self.opt.baudrate, on_receive=on_rx, on_send=on_tx)
        except LinkError as e:
            raise HilInputError(str(e)) from None

    # the protocol steps ------------------------------------------------------------

    def _await(self, kinds: tuple[type, ...], timeout_s: float) -> tuple[float, P.Frame] | None:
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

    def _handshake(self) -> P.Info:
        for _ in range(3):
            self.link.send(P.Hello(layout_hash=P.LAYOUT_HASH))
            got = self._await((P.Info,), self.opt.handshake_timeout_s / 3)
            if got is not None:
                info = got[1].message
                if info.layout_hash != P.LAYOUT_HASH:
                    raise HilInputError(
                        f"the robot speaks another protocol layout (hash {info.layout_hash:#010x}, "
                        f"firmware {info.fw_major}.{info.fw_minor}.{info.fw_patch}); this host speaks "
                        f"{P.LAYOUT_HASH:#010x}, protocol version {P.PROTOCOL_VERSION}")
                return info
            if not self.link.alive:
                break
        seen = self.link.decoder.last_version_seen
        if seen is not None:
            raise HilInputError(f"the robot speaks protocol version {seen}; this host speaks "
                                f"version {P.PROTOCOL_VERSION}")
        why = f" ({self.link.error})" if self.link.error else ""
        raise LinkFailure(f"no answer to HELLO from {self.opt.port} within {self.opt.handshake_timeout_s:g} s{why}")

    def _set_gains(self, kp: float, ki: float, kd: float) -> P.GainsAck:
        seq = self.link.send(P.SetGains(kp=kp, ki=ki, kd=kd))
        got = self._await((P.GainsAck,), 1.0)
        if got is None or got[1].message.acked_seq != seq:
            raise LinkFailure(f"the robot did not acknowledge SET_GAINS within 1 s (port {self.opt.port})")
        ack = got[1].message
        if ack.result != P.GAINS_OK:
            raise HilInputError(f"the robot rejected the gains kp={kp:g}, ki={ki:g}, kd={kd:g}")
        self.core.set_gains(ack.kp, ack.ki, ack.kd)
        return ack

    def _ping(self, n: int) -> None:
        for _ in range(n):
            token = time.perf_counter_ns() // 1000
            self.link.send(P.Ping(token=token))
            got = self._await((P.Pong,), 0.5)
            if got is not None and got[1].message.token == token:
                self.link.rtt_s.append(got[0] - token * 1e-6)

    # the run -------------------------------------------------------------------------

    def run(self) -> Result:
        opt = self.opt
        if opt.record is not None:
            meta = {"format": 1, "protocol_version": P.PROTOCOL_VERSION, "layout_hash": P.LAYOUT_HASH,
                    "started_wall": self._wall0, "duration_s": opt.duration_s, "passive": opt.passive,
                    "shadow": opt.shadow, **opt.meta}
            self.session = SessionWriter(opt.record, meta=meta, t0=self._perf0)
        try:
            self.link = self._open_link()
            info = self._handshake()
            self.core = core = HostCore(self.scenario, info, duration_s=opt.duration_s, wall_t0=self._wall0,
                                        start_on_armed=not opt.passive, shadow=opt.shadow)
            if opt.gains is not None:
                self._set_gains(*opt.gains)
            self._ping(5)
            for s in self.sinks:
                s.on_start(core)
            self._loop(core)
            wall = time.perf_counter() - self._perf0
            result = core.result(wall_time_s=wall)
            result.metrics["link"] = self._link_summary()
            for s in self.sinks:
                s.on_finish(core, result)
            return result
        finally:
            self._shutdown()

    def _loop(self, core: HostCore) -> None:
        opt = self.opt
        link = self.link
        period = 1.0 / core.control_rate_hz
        arm_pending = not opt.passive
        last_arm_sent = -1.0
        last_rx: float | None = None
        late = False
        stale_prev: int | None = None
        stale_rising = 0
        link.mark(lambda: self._event("control_start", "the host loop takes over"))
        if arm_pending:
            link.send(P.Command(0.0, 0.0, P.ENABLE | P.ARM))
            last_arm_sent = time.perf_counter()
        started = time.perf_counter()
        while True:
            dropped_before = link.decoder.stats.bytes_dropped
            item = link.recv(timeout_s=opt.telemetry_timeout_s)
            if item is None:
                junk = link.decoder.stats.bytes_dropped - dropped_before
                if link.error:
                    cause = f"the port went away ({link.error})"
                elif junk:
                    cause = (f"no valid frame for {opt.telemetry_timeout_s * 1e3:.0f} ms, only garbage "
                             f"({junk} bytes dropped: wrong baud rate, or not this protocol?)")
                else:
                    cause = f"no telemetry for {opt.telemetry_timeout_s * 1e3:.0f} ms"
                if not self._recover(cause):
                    raise LinkFailure(f"{cause} on {opt.port}")
                link = self.link
                arm_pending, last_rx, late = not opt.passive, None, False
                link.send(P.Command(0.0, 0.0, P.ENABLE | P.ARM))
                last_arm_sent = time.perf_counter()
                continue
            t_rx, frame = item
            m = frame.message
            if isinstance(m, P.GainsAck):
                core.set_gains(m.kp, m.ki, m.kd)
                continue
            if isinstance(m, P.Pong):
                link.rtt_s.append(t_rx - m.token * 1e-6)
                continue
            if not isinstance(m, P.Telemetry):
                continue
            if last_rx is not None and t_rx - last_rx > 3 * period:
                if not late:
                    self.late_warnings += 1
                    self._event("warning", f"telemetry late by {(t_rx - last_rx) * 1e3:.1f} ms "
                                           f"({(t_rx - last_rx) / period:.1f} periods)")
                late = True
            else:
                late = False
            last_rx = t_rx
            if stale_prev is not None and m.stale_commands != stale_prev:
                stale_rising += 1
                if stale_rising >= 5:
                    # our COMMANDs keep reading as old: the robot's window is off (a garbled
                    # frame with a far-ahead seq got through); HELLO resets it
                    link.send(P.Hello(layout_hash=P.LAYOUT_HASH))
                    self._event("warning", "the robot keeps rejecting commands as stale; sent HELLO")
                    stale_rising = 0
            else:
                stale_rising = 0
            stale_prev = m.stale_commands
            armed = bool(m.status & P.STATUS_ARMED)
            if armed:
                arm_pending = False
            elif not opt.passive and core.t0_us is not None and not arm_pending:
                arm_pending = True
                self._event("watchdog", "the robot reports itself disarmed"
                            + (" by its watchdog" if m.status & P.STATUS_WATCHDOG else "") + "; re-arming")
            if core.t0_us is None and not opt.passive and time.perf_counter() - started > opt.handshake_timeout_s:
                raise LinkFailure(f"the robot on {opt.port} did not arm within {opt.handshake_timeout_s:g} s")
            out = core.on_telemetry(m, host_time_s=t_rx - self._perf0)
            if out is HostCore.FINISHED:
                return
            if out is None:
                if arm_pending and time.perf_counter() - last_arm_sent > 0.05:
                    link.send(P.Command(0.0, 0.0, P.ENABLE | P.ARM))  # the first one may have been lost
                    last_arm_sent = time.perf_counter()
                continue
            if not opt.passive:
                flags = P.ENABLE | (P.ARM if arm_pending else 0)
                try:
                    link.send(P.Command(out[0], out[1], flags))
                except LinkError:
                    continue  # the next recv reports the port's fate
                self.latency_s.append(time.perf_counter() - t_rx)
            for s in self.sinks:
                s.on_step(core, core.rows - 1)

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
                self._handshake()
            except (LinkFailure, LinkError, HilInputError):
                self._old_stats.append(self.link.stats())
                self.link.close()
                continue
            self.reconnects += 1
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
                    link.send(P.Command(0.0, 0.0, 0))  # stop and disarm before letting go
            link.close()
        if self.session is not None:
            self.session.close()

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
            "late_warnings": self.late_warnings, "reconnects": self.reconnects,
            "rx_seq_last": self.link.rx_seq.last_in,
            "control_rate_hz": self.core.control_rate_hz if self.core else None,
        }
