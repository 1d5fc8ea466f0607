"""The host's computation with no I/O (`HostCore`): a robot's word in (a TELEMETRY frame, a
ROSArduinoBridge `e` reply), the control step, the record, the mirror and the shadow, the
setpoints out. The live host (`hil.host.live`), `twin replay` and the ROSArduinoBridge
host all feed it, which is why a replay reproduces the live run's numbers.

Over 400 lines: one per-sample computation, its record and its two twins (mirror and
shadow), which read in the order a frame meets them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import mujoco
import numpy as np

from hil import protocol
from twin.core.config import resolve
from twin.core.control import ControlParams, ControlState, Observation, control_step, count_delta
from twin.core.model import load_robot
from twin.core.plant import Plant
from twin.core.record import COLUMNS, RunRecord
from twin.core.scenario import Scenario
from twin.core.sim import Result
from twin.errors import TwinError
from twin.firmwares import make_firmware
from twin.outputs.metrics import compute_metrics


class HilExtra(NamedTuple):
    """The HIL row's columns beyond a sim's: the robot's clock, the host's, the status
    bits, the shadow twin's prediction and its divergence from the robot."""

    robot_time_s: float
    wall_time_s: float
    status: float
    x_shadow: float
    y_shadow: float
    theta_shadow: float
    wL_shadow: float
    wR_shadow: float
    div_pos: float
    div_wL: float
    div_wR: float
    div_cL: float  # shadow minus robot, encoder counts: what quantisation cannot hide
    div_cR: float


HIL_EXTRA = HilExtra._fields
HIL_COLUMNS = COLUMNS + HIL_EXTRA


class HilInputError(TwinError):
    """A bad port, a busy port, a robot that speaks another protocol: exit 2."""


class LinkFailure(TwinError):
    """The link failed during a run (silence, a vanished port): exit 1."""

    exit_code = 1


def end_session(session, raised: BaseException | None) -> None:
    """A host's session file finished: its END record says how the run ended (from the
    exception it raised, or none), then the file closes, after the host's last stop
    COMMAND so that its last frame is that. A run that failed before the robot said
    anything leaves no file: it holds nothing unrepeatable, and the same command may be
    run again without --force."""
    if raised is None:
        outcome, text = "completed", ""
    else:
        text = str(raised).strip().splitlines()[0] if str(raised).strip() else type(raised).__name__
        if isinstance(raised, KeyboardInterrupt):
            outcome, text = "interrupted", type(raised).__name__
        elif isinstance(raised, LinkFailure):
            outcome = "link_lost"
        elif isinstance(raised, TwinError):
            outcome = "refused"
        else:
            outcome = "failed"
    session.end(time.perf_counter(), outcome, text)
    session.close()
    if raised is not None:
        session.discard_if_silent()


def firmware_settings(info: protocol.Info) -> dict[str, Any]:
    """What the robot's INFO says of its firmware, as `[firmware]` keys of the paper's kind
    (the supply left to the robot file where an INFO of the first layout did not say it)."""
    said = {"encoder_cpr": info.encoder_cpr, "rate_hz": float(info.firmware_rate_hz),
            "watchdog_s": max(info.watchdog_ms, 1) / 1e3, "kp": info.kp, "ki": info.ki, "kd": info.kd,
            "supply_voltage_v": info.supply_voltage_v}
    return {k: v for k, v in said.items() if v is not None}


@dataclass(frozen=True)
class RobotLink:
    """What the host knows of the robot before the run, whatever its dialect: the
    firmware settings it reports or is configured with, and the control rate."""

    firmware_settings: dict[str, Any]
    control_rate_hz: float | None = None
    wheel_limit_rad_s: float | None = None  # the robot's own clamp (rule 4), where it says

    @classmethod
    def from_info(cls, info: protocol.Info) -> RobotLink:
        """Our protocol's INFO: the robot says its rates, resolution, gains, limit and supply."""
        return cls(firmware_settings(info), float(info.telemetry_rate_hz), info.wheel_limit_rad_s)

    def as_meta(self) -> dict[str, Any]:
        return {"firmware_settings": self.firmware_settings, "control_rate_hz": self.control_rate_hz,
                "wheel_limit_rad_s": self.wheel_limit_rad_s}


NAN = math.nan


class RobotSample(NamedTuple):
    """One period's word from the robot: its time (s; the robot's clock, or the host's for
    a board without one), its encoder counters, and what it reports of itself (NaN where
    the dialect carries nothing: ROSArduinoBridge reports counts alone)."""

    time_s: float
    counts_left: int
    counts_right: int
    w_left: float = NAN
    w_right: float = NAN
    duty_left: float = NAN
    duty_right: float = NAN
    status: int = 0
    armed: bool = True
    seq: int | None = None  # the frame's sequence number (None: a dialect without one)
    command_seq: int | None = None  # the last COMMAND the robot reports applying
    command_ticks: int | None = None  # the ticks the robot has run on it, this sample's included
    previous_command_ticks: int | None = None  # the ticks the COMMAND before it ran

    @classmethod
    def from_telemetry(cls, tel: protocol.Telemetry, seq: int | None = None) -> RobotSample:
        return cls(tel.robot_time_us * 1e-6, tel.counts_left, tel.counts_right, tel.w_left, tel.w_right,
                   tel.duty_left, tel.duty_right, tel.status, bool(tel.status & protocol.STATUS_ARMED), seq,
                   tel.last_command_seq, tel.command_ticks, tel.previous_command_ticks)


def f32_round(x: float) -> float:
    """A gain as the robot holds it (f32), printed without the float noise of its
    widening to double: 0.0127, not 0.01269999984651804."""
    return float(f"{x:.7g}")


#: a clock that jumps again within this much reference time of its last jump cannot carry it
CLOCK_JUMPS_TOO_CLOSE_S = 1.0


class HostCore:
    """The host's computation, frame by frame: `on_telemetry` runs `twin.core.control.control_step`
    and fills a `twin.core.record.RunRecord` (`record`), which metrics and Rerun read."""

    FINISHED = object()

    def __init__(self, scenario: Scenario, link: RobotLink | protocol.Info, *, duration_s: float, wall_t0: float = 0.0,
                 start_on_armed: bool = True, shadow: bool = True, source: str = "hil",
                 setpoints: Any = None) -> None:
        """`link`: what the robot said of itself (our protocol's INFO) or what the host
        knows of it; `setpoints`: a function of time (s) giving (w_left, w_right) in
        rad/s to send instead of the law's (an excitation run, `twin.studies.excite`).

        Long: it binds, once, what the per-frame step reads, one assignment each.
        """
        if isinstance(link, protocol.Info):
            link = RobotLink.from_info(link)
        self.scenario = sc = scenario
        self.link = link
        self.setpoints = setpoints
        self.duration_s = duration_s
        self.wall_t0 = wall_t0
        self.start_on_armed = start_on_armed
        self.robot = load_robot(sc.model, timestep_s=sc.physics_timestep_s)
        self.model, self.data = self.robot.model, self.robot.data
        self.robot.reset(sc.x0_m, sc.y0_m, sc.theta0_rad)
        # the robot's word (INFO), not the scenario, says how it runs
        self.config = cfg = resolve(sc, self.robot, control_rate_hz=link.control_rate_hz,
                                    firmware_overrides=link.firmware_settings)
        lim = link.wheel_limit_rad_s
        if lim is not None and lim < np.float32(cfg.tracking.wheel_speed_max_rad_s):  # INFO's f32
            # the law scales both wheels to the robot's clamp, keeping the curvature,
            # rather than leave rule 4 to clamp one wheel and bend the path
            cfg = replace(cfg, tracking=replace(cfg.tracking, wheel_speed_max_rad_s=lim),
                          limits=replace(cfg.limits, wheel_speed_max_rad_s=lim))
        self.config = cfg
        self.control_rate_hz = cfg.control_rate_hz
        self.supply_v = cfg.firmware.supply_voltage_v
        self.cpr = cfg.firmware.encoder_cpr
        # a HIL host has no ground truth: the law always runs on odometry
        self.params = ControlParams(cfg.tracking, 2.0 * math.pi / self.cpr, truth=False)
        n = math.ceil(duration_s * self.control_rate_hz) + 2
        self.shadow: Plant | None = None
        if shadow:
            srobot = load_robot(sc.model, timestep_s=sc.physics_timestep_s)
            self.shadow = Plant(srobot, make_firmware(cfg.firmware), seed=sc.seed)
            self.shadow.reset(sc.x0_m, sc.y0_m, sc.theta0_rad)
            self._shadow_ticks = 0
        #: where a rebooted robot's firmware started again, in reference time: the shadow's
        #: restarts there too, with the gains the robot boots with (INFO's, before any
        #: SET_GAINS) or those it acknowledged since (the host sends --gains again on a
        #: reconnect), and is put back on the robot's odometry (`_resync_shadow`)
        self._robot_booted_at: float | None = None
        self._resync = False
        self._boot_gains = {"kp": cfg.firmware.kp, "ki": cfg.firmware.ki, "kd": cfg.firmware.kd}
        self._gains_since_sample: dict[str, float] | None = None
        self.record = RunRecord.empty(
            sc, n, columns=HIL_COLUMNS, timestep_s=cfg.timestep_s, firmware_rate_hz=cfg.firmware_rate_hz,
            control_rate_hz=cfg.control_rate_hz, gains=cfg.gains(), limits=cfg.limits,
            firmware_kind=cfg.firmware.kind, model=self.model, data=self.data,
            shadow_model=self.shadow.model if self.shadow else None,
            shadow_data=self.shadow.data if self.shadow else None,
            timelines=(("robot_time", "robot_time_s", "duration"), ("wall_time", "wall_time_s", "timestamp")),
            source=source)
        self.record.gains.update({k: f32_round(v) for k, v in self.record.gains.items()})
        self.log = self.record.log
        self.t0_s: float | None = None
        self._last: RobotSample | None = None
        self._last_host_s = 0.0
        self._host_t0_s = 0.0
        self._t_last = 0.0
        self._across_gap = False
        self._last_jump_t: float | None = None
        #: what happened to the robot's clock, for the host to report: dicts of kind, text, times
        self.clock_events: list[dict[str, Any]] = []
        #: why the run cannot go on (a clock that keeps jumping), or None
        self.failure: str | None = None
        #: the COMMANDs on the wire, by sequence number: (w_left, w_right, flags), for the shadow
        self._sent: dict[int, tuple[float, float, int]] = {}
        self._shadow_seq: int | None = None
        self.state: ControlState | None = None
        q = self.robot
        self._q0 = q.chassis_qpos
        self._ql, self._qr = q.left.qpos, q.right.qpos

    @property
    def rows(self) -> int:
        return self.record.rows

    def set_gains(self, **gains: float) -> None:
        """The robot acknowledged new gains (by name: kp, ki, kd, and ko for an integer
        firmware): the record and the shadow's firmware take them."""
        self.record.gains.update({k: f32_round(v) for k, v in gains.items()})
        if self.shadow is not None:
            self.shadow.firmware.set_gains(**gains)
            # acknowledged after the robot's last sample: gains it took since a reboot that
            # the next sample may reveal (the shadow's restart keeps them, not the boot gains)
            self._gains_since_sample = dict(gains)

    def on_sent(self, message: protocol.Message, seq: int) -> None:
        """A frame the host put on the wire (live, or read back from a session): the
        COMMANDs, by sequence number, are how the shadow learns which setpoint the robot
        reports applying; a HELLO starts the robot's numbering afresh."""
        if isinstance(message, protocol.Hello):
            self._sent.clear()
            self._shadow_seq = None
        elif isinstance(message, protocol.Command):
            self._sent[seq] = (message.w_left, message.w_right, message.flags)
            if len(self._sent) > 512:  # a robot reports within a few periods; keep a few seconds
                del self._sent[next(iter(self._sent))]

    def new_link(self) -> None:
        """The link was restored (a reconnect): the next frame's sequence number says
        nothing of the last one's, so its clock is checked against the host's."""
        self._across_gap = True

    def on_frame(self, message: protocol.Message, *, host_time_s: float,
                 seq: int | None = None) -> tuple[float, float] | object | None:
        """The one per-frame function of the live host and of replay: GAINS_ACK updates the
        gains, TELEMETRY runs the step; what to send back (or None, or FINISHED) is
        returned. Other messages are the link's business. `publish` then shows the new
        row to the sinks (the live host does so after its COMMAND is on the wire)."""
        if isinstance(message, protocol.GainsAck):
            self.set_gains(kp=message.kp, ki=message.ki, kd=message.kd)
            return None
        if not isinstance(message, protocol.Telemetry):
            return None
        return self.on_telemetry(message, host_time_s=host_time_s, seq=seq)

    def publish(self, sinks) -> None:
        for s in sinks:
            s.on_step(self.record, self.record.rows - 1)

    @property
    def started(self) -> bool:
        return self.t0_s is not None

    def on_telemetry(self, tel: protocol.Telemetry, *, host_time_s: float,
                     seq: int | None = None) -> tuple[float, float] | object | None:
        return self.on_sample(RobotSample.from_telemetry(tel, seq), host_time_s=host_time_s)

    def on_sample(self, smp: RobotSample, *, host_time_s: float) -> tuple[float, float] | object | None:
        """One period: (w_left, w_right) to send, None before the run starts, or FINISHED."""
        sc, run = self.scenario, self.record
        if self.t0_s is None:
            if self.start_on_armed and not smp.armed:
                return None
            self.t0_s = smp.time_s
            self.state = ControlState.start(sc.x0_m, sc.y0_m, sc.theta0_rad,
                                            counts=(smp.counts_left, smp.counts_right))
            self._last = smp
            self._host_t0_s = self._last_host_s = host_time_s
            # the robot's counters need not start at 0 (nor the shadow's): compare travel
            self._count0 = (0.0, 0.0)
            if self.shadow is not None:
                c = self.shadow.firmware.counts
                self._count0 = (float(count_delta(c[0], smp.counts_left)), float(count_delta(c[1], smp.counts_right)))
        elif not self._rebase_clock(smp, host_time_s):
            return self.FINISHED
        self._across_gap = False
        self._last_host_s = host_time_s
        t = smp.time_s - self.t0_s
        self._t_last = t
        if t > self.duration_s + 0.5 / self.control_rate_hz or run.rows >= len(run.table):
            return self.FINISHED
        k = 2.0 * math.pi / self.cpr
        wl_m, wr_m = smp.w_left, smp.w_right
        if math.isnan(wl_m):
            # the robot reports no speed: the host's own estimate from the counts
            last, dt = self._last, smp.time_s - self._last.time_s
            wl_m = count_delta(smp.counts_left, last.counts_left) * k / dt if dt > 0 else 0.0
            wr_m = count_delta(smp.counts_right, last.counts_right) * k / dt if dt > 0 else 0.0
        self._last = smp
        supply = self.supply_v
        obs = Observation(wL_meas=wl_m, wR_meas=wr_m, wL_true=wl_m, wR_true=wr_m,
                          duty_L=smp.duty_left, duty_R=smp.duty_right, volt_L=smp.duty_left * supply,
                          volt_R=smp.duty_right * supply)
        ref = sc.trajectory.sample(t, unwrap=False)
        rec, self.state = control_step(t, ref, smp.counts_left, smp.counts_right, obs, self.state, self.params)
        # the robot's pose is its odometry: the PC knows no other
        rec = rec._replace(x=rec.x_odom, y=rec.y_odom, theta=rec.theta_odom)
        if self.setpoints is not None:
            wl, wr = self.setpoints(t)
            rec = rec._replace(wL_cmd=wl, wR_cmd=wr)
        self._mirror(rec.x, rec.y, rec.theta, smp.counts_left * k, smp.counts_right * k)
        sx, sy, sth, swl, swr, scl, scr = self._advance_shadow(t, rec.wL_cmd, rec.wR_cmd, smp)
        self._gains_since_sample = None
        if self._resync:
            sx, sy, sth = self._resync_shadow(rec, smp, (sx, sy), scl, scr)
        dcl = count_delta(scl, smp.counts_left) if scl is not None else math.nan
        dcr = count_delta(scr, smp.counts_right) if scr is not None else math.nan
        extra = HilExtra(smp.time_s, self.wall_t0 + host_time_s, float(smp.status),
                         sx, sy, sth, swl, swr, math.hypot(sx - rec.x, sy - rec.y), swl - wl_m, swr - wr_m,
                         float(dcl) - self._count0[0], float(dcr) - self._count0[1])
        run.append((*rec, *extra))
        run.let_go_behind()  # a long session's rows leave RAM behind it (twin.core.record.RAM_ROWS)
        return rec.wL_cmd, rec.wR_cmd

    def _rebase_clock(self, smp: RobotSample, host_time_s: float) -> bool:
        """Whether the robot's clock runs on from the last frame; if it does not (it went
        back, as after a reboot, or jumped), the reference time goes on from where it was
        and the jump is noted in `clock_events`. False when that cannot be done: the clock
        jumped again within `CLOCK_JUMPS_TOO_CLOSE_S` (the reason in `failure`)."""
        last = self._last
        if smp.seq is None:
            return True  # a dialect whose time is the host's own: it cannot jump
        period = 1.0 / self.control_rate_hz
        advance = smp.time_s - last.time_s
        host_dt = host_time_s - self._last_host_s
        # the robot's clock against the host's, over the run so far (an emulator at --speed
        # N runs N times faster); unknown until the run has lasted a little
        span = self._last_host_s - self._host_t0_s
        rate = self._t_last / span if span > 0.2 and self._t_last > 0 else None
        if self._across_gap:
            # a new link: only the host's clock says how long the gap was
            expected = rate * host_dt if rate is not None else None
            jumped = advance <= 0 or (expected is not None and abs(advance - expected) > max(10 * period,
                                                                                             0.5 * expected))
            # in whole periods: the reference's instants stay on the robot's own grid
            step = max(1, round(expected / period)) * period if expected is not None else period
        else:
            # one link: the robot numbers every frame, so its clock can have advanced by at
            # most one telemetry period a frame (a frame lost on the way is a number skipped)
            frames = (smp.seq - last.seq) % 65536 or 1
            jumped = advance <= 0 or advance > 1.5 * frames * period + period
            step = min(frames, 100) * period
        if not jumped:
            return True
        t_new = self._t_last + step
        how = (f"went back from {last.time_s:.3f} s to {smp.time_s:.3f} s (a reboot?)" if advance <= 0
               else f"jumped by {advance:+.3f} s where {step:.3f} s was due")
        if self._last_jump_t is not None and t_new - self._last_jump_t < CLOCK_JUMPS_TOO_CLOSE_S:
            self.failure = (f"the robot's clock {how}, {t_new - self._last_jump_t:.2f} s after its last jump: "
                            f"a clock that keeps jumping cannot time the reference")
            return False
        self._last_jump_t = t_new
        self.t0_s = smp.time_s - t_new
        # a clock that went back (or ran on less than the gap took) restarted, and the
        # firmware's counters with it: odometry goes on from where it was, losing only what
        # the wheels turned between the two frames (little: the robot brakes when it loses
        # its host, and a fresh firmware starts disarmed)
        dl = count_delta(smp.counts_left, self.state.counts_left)
        dr = count_delta(smp.counts_right, self.state.counts_right)
        rebased = advance < step
        if rebased:
            self.state = self.state._replace(counts_left=smp.counts_left, counts_right=smp.counts_right)
            self._count0 = (self._count0[0] - dl, self._count0[1] - dr)
            if self._across_gap:
                # a robot that rebooted (a fresh firmware streams only after a HELLO, so
                # not within one link): its firmware, and the shadow's, start afresh
                self._robot_booted_at = t_new - smp.time_s  # its clock counts from its boot
                self._resync = self.shadow is not None
        self._last = smp
        self.clock_events.append({
            "kind": "clock_jump", "robot_time_s": smp.time_s, "previous_robot_time_s": last.time_s,
            "text": f"the robot's clock {how}; the reference time goes on from {t_new:.2f} s"
                    + ("; its encoder counters restarted, odometry goes on from the last pose" if rebased else "")})
        return True

    def _mirror(self, x: float, y: float, theta: float, ql: float, qr: float) -> None:
        qp = self.data.qpos
        q0 = self._q0
        qp[q0], qp[q0 + 1] = x, y
        qp[q0 + 3], qp[q0 + 4], qp[q0 + 5], qp[q0 + 6] = math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)
        qp[self._ql], qp[self._qr] = ql, qr
        mujoco.mj_kinematics(self.model, self.data)

    def _advance_shadow(self, t: float, wl: float, wr: float, smp: RobotSample) -> tuple:
        """Step the shadow to the robot's sample at t, its setpoints changing at the tick the
        robot's did. TELEMETRY says which COMMAND the robot last applied
        (`last_command_seq`), how many ticks it has run on it, this sample's tick included
        (`command_ticks`), and how many the COMMAND before it ran (`previous_command_ticks`):
        the shadow applies each before the tick the robot first ran it at, however late it
        came. A late COMMAND and the next one that share a telemetry period are both
        applied where they were, so the shadow is exact while at most two COMMANDs land in
        one period; a COMMAND lost is lost in the shadow too. A session of an earlier
        layout, without the ticks: the shadow applies a newly reported COMMAND at the
        first tick since the last frame, where one on time lands. Without either word (a
        passive host, a dialect with no sequence numbers) a setpoint takes effect at the
        tick after the TELEMETRY it answers."""
        sh = self.shadow
        if sh is None:
            return (*(math.nan,) * 5, None, None)
        dt = sh.firmware_period_s
        fw = sh.firmware
        if self._robot_booted_at is not None:
            # the robot rebooted: its firmware started afresh (disarmed, the PIDs cleared,
            # the boot gains), and so does the shadow's, at that tick
            self._shadow_to(self._robot_booted_at)
            self._robot_booted_at = None
            fw.reset()
            fw.set_gains(**(self._gains_since_sample or self._boot_gains))
        seq, ticks = smp.command_seq, smp.command_ticks
        aligned = seq is not None and self.start_on_armed
        if aligned and seq != self._shadow_seq and seq in self._sent:
            if ticks:  # the tick at t ran it as its command_ticks-th
                first = t - (ticks - 1) * dt
                before = self._command_before(seq)
                if smp.previous_command_ticks and before is not None and before != self._shadow_seq:
                    # the one before it, never reported: superseded within the period
                    self._shadow_to(first - smp.previous_command_ticks * dt)
                    self._shadow_command(self._sent[before])
                self._shadow_to(first)
            self._shadow_command(self._sent[seq])
            self._shadow_seq = seq
        self._shadow_to(t)
        sx, sy, sth = sh.true_pose()  # the state the robot's encoders sampled at t
        if self._shadow_ticks * dt < t + 1e-9:  # the robot's tick at t
            sh.tick()
            self._shadow_ticks += 1
        swl, swr = fw.measured_rad_s  # from that tick's sample, as the TELEMETRY's
        scl, scr = fw.counts
        if not aligned:
            fw.command(wl, wr, now_s=t)
        return sx, sy, sth, swl, swr, scl, scr

    def _resync_shadow(self, rec, smp: RobotSample, was: tuple[float, float], scl: int, scr: int) -> tuple:
        """After a reboot, the shadow goes on from the robot's odometry and its counters:
        what the wheels turned while the robot's counters restarted is lost to odometry
        (not to the shadow), and would stand as a divergence for the rest of the run. The
        clock event says how far apart they were."""
        self._resync = False
        self.shadow.place(rec.x, rec.y, rec.theta)
        self._count0 = (float(count_delta(scl, smp.counts_left)), float(count_delta(scr, smp.counts_right)))
        apart = math.hypot(was[0] - rec.x, was[1] - rec.y)
        for e in self.clock_events:
            if e["kind"] == "clock_jump":
                e["text"] += f"; the shadow, {apart * 1e3:.1f} mm from it, goes on from there"
        return rec.x, rec.y, rec.theta

    def _shadow_to(self, t: float) -> None:
        """Run the shadow's ticks before t."""
        sh, dt = self.shadow, self.shadow.firmware_period_s
        while self._shadow_ticks * dt < t - 1e-9:
            sh.tick()
            self._shadow_ticks += 1

    def _command_before(self, seq: int) -> int | None:
        """The sequence number of the last COMMAND sent before `seq` (the host numbers every
        frame it sends in one count, so it need not be seq - 1), or None."""
        for back in range(1, 64):
            s = (seq - back) & 0xFFFF
            if s in self._sent:
                return s
        return None

    def _shadow_command(self, sent: tuple[float, float, int]) -> None:
        """A COMMAND into the shadow's firmware as the robot took it: its flags too, so a
        shadow whose watchdog tripped stays stopped until the host's ARM, as the robot
        does. The first COMMAND the shadow applies arms it: the robot was armed at the
        sample the shadow starts from."""
        wl, wr, flags = sent
        self.shadow.firmware.command(wl, wr, now_s=self._shadow_ticks * self.shadow.firmware_period_s,
                                     arm=bool(flags & protocol.ARM) or self._shadow_seq is None,
                                     enable=bool(flags & protocol.ENABLE))

    def drive(self, loop: Callable[[], None], *, sinks: Sequence, wall0: float,
              link: Callable[[], dict[str, Any]]) -> Result:
        """A host's run around its dialect's `loop`: the sinks start, the loop runs, the
        result carries the link's statistics, the sinks finish."""
        for s in sinks:
            s.on_start(self.record)
        loop()
        result = self.result(wall_time_s=time.perf_counter() - wall0)
        result.metrics["link"] = link()
        for s in sinks:
            s.on_finish(self.record, result)
        return result

    def result(self, *, wall_time_s: float) -> Result:
        run = self.record
        metrics = compute_metrics(run, wall_time_s=wall_time_s)
        n = run.rows
        if n and self.shadow is not None:
            log = self.log
            # in chunks, so a long session's table is read in bounded memory: maxima, and
            # the RMS as a NaN-skipping sum of squares over a count (np.nanmean's own sum)
            pos_max, sq, cnt, counts_max = [], [0.0, 0.0], [0, 0], []
            for lo, hi in run.chunks():
                pos_max.append(np.nanmax(log["div_pos"][lo:hi]))
                for i, (a, b) in enumerate((("div_wL", "div_wR"), ("div_cL", "div_cR"))):
                    both = np.concatenate([log[a][lo:hi], log[b][lo:hi]])
                    sq[i] += float(np.nansum(both ** 2))
                    cnt[i] += int(np.count_nonzero(~np.isnan(both)))
                    if i:
                        counts_max.append(np.nanmax(np.abs(both)))
            metrics["shadow"] = {
                "position_divergence_final_m": float(log["div_pos"][n - 1]),
                "position_divergence_max_m": float(np.nanmax(pos_max)),
                "wheel_speed_divergence_rms_rad_s": float(np.sqrt(sq[0] / cnt[0])) if cnt[0] else math.nan,
                # at 6400 counts/rev and 200 Hz a count is 0.2 rad/s of speed, so the speed
                # figure is mostly quantisation; the angle in counts is not
                "encoder_divergence_rms_counts": float(np.sqrt(sq[1] / cnt[1])) if cnt[1] else math.nan,
                "encoder_divergence_max_counts": float(np.nanmax(counts_max)),
            }
        return Result(self.scenario, self.log, metrics, wall_time_s, self.record)
