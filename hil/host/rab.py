"""`twin hil --firmware ros_arduino_bridge`: the Lyapunov law driving a ROSArduinoBridge board.

    host = RabHost(scenario, RabHostOptions(port="/dev/ttyACM0", duration_s=150))
    result = host.run()            # metrics like twin sim's, plus the link's figures

Per control period, on the host's clock (the board has none): `e` for the encoder
counts, the run core's step (`hil.host.HostCore.on_sample`: odometry, the law, the
record, the mirror, and the shadow running the same firmware model), `m` in ticks per
PID frame with the fraction carried from period to period (`SpeedToTicks`), then the
sinks. The period defaults to the board's PID frame (33 ms); a scenario's
`timing.control_rate_hz` sets another. A reply that does not come within its timeout is
a lost link: the run ends with one line, after a last `m 0 0` (the board's own 2 s
auto-stop halts it anyway if that is lost too).

The session file (`--record`) holds every line sent and every reply, with the host's
times; `twin replay` feeds the recorded `e` replies to the same `HostCore` at the
recorded times, so it reproduces the live run's log and metrics.
"""

from __future__ import annotations

import contextlib
import statistics
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from hil.host import HilInputError, HostCore, LinkFailure, RobotLink, RobotSample, end_session
from hil.host.rab_client import RabClient
from hil.session import SessionWriter
from twin.core.config import resolve
from twin.core.model import load_robot
from twin.core.scenario import Scenario
from twin.core.sim import Result
from twin.firmwares import with_kind
from twin.firmwares.ros_arduino_bridge import RosArduinoBridgeConfig, SpeedToTicks

DIALECT = "ros_arduino_bridge"


def as_rab(scenario: Scenario) -> Scenario:
    """The scenario with the ROSArduinoBridge firmware kind (its own [firmware] keys kept
    when it already names that kind)."""
    return replace(scenario, firmware=with_kind(scenario.firmware, RosArduinoBridgeConfig.kind))


def robot_link(scenario: Scenario, *, encoder_cpr: int | None = None) -> RobotLink:
    """What the host knows of the board before the run: its firmware config, from the
    scenario and the model (the dialect has no INFO), and the control rate."""
    sc = as_rab(scenario)
    over = {"encoder_cpr": encoder_cpr} if encoder_cpr else {}
    cfg = resolve(sc, load_robot(sc.model, timestep_s=sc.physics_timestep_s), firmware_overrides=over)
    return RobotLink(firmware_settings=dict(over), control_rate_hz=cfg.control_rate_hz)


@dataclass(frozen=True)
class RabHostOptions:
    port: str
    duration_s: float
    baudrate: int | None = None  # None: the firmware config's (57600)
    gains: tuple[int, int, int, int] | None = None  # kp, kd, ki, ko sent with `u`
    encoder_cpr: int | None = None  # None: the scenario's [firmware], else the model's
    record: Path | None = None
    shadow: bool = True
    timeout_s: float = 1.0  # diffdrive_arduino's
    #: robot seconds per host second: 1 for a board; an emulator run at --speed N keeps its
    #: robot time N times the wall clock, and the board has no clock to say so
    speed: float = 1.0
    boot_timeout_s: float = 5.0
    meta: dict[str, Any] = field(default_factory=dict)


class RabHost:
    def __init__(self, scenario: Scenario, options: RabHostOptions, *, sinks=()) -> None:
        if not (options.speed > 0 and options.speed < float("inf")):
            raise HilInputError(f"speed must be > 0, got {options.speed:g}")
        self.scenario = as_rab(scenario)
        self.opt = options
        self.sinks = list(sinks)
        self.link = robot_link(self.scenario, encoder_cpr=options.encoder_cpr)
        self.core: HostCore | None = None
        self.client: RabClient | None = None
        self.session: SessionWriter | None = None
        self.late = 0
        self.skipped_periods = 0  # periods a late host let go rather than bunch up
        self._raised: BaseException | None = None  # what ended the run, for the session's END
        self._perf0 = time.perf_counter()
        self._wall0 = time.time()

    def _record(self, kind: str):
        if self.session is None:
            return None
        write = self.session.tx if kind == "tx" else self.session.rx
        return lambda t, data: write(t, data)

    def run(self) -> Result:
        opt = self.opt
        if opt.record is not None:
            meta = {"format": 1, "dialect": DIALECT, "started_wall": self._wall0, "duration_s": opt.duration_s,
                    "speed": opt.speed, "shadow": opt.shadow, "link": self.link.as_meta(), **opt.meta}
            self.session = SessionWriter(opt.record, meta=meta, t0=self._perf0)
        self.core = core = HostCore(self.scenario, self.link, duration_s=opt.duration_s, wall_t0=self._wall0,
                                    start_on_armed=False, shadow=opt.shadow)
        fw = core.config.firmware
        try:
            self.client = RabClient.open(opt.port, baud=opt.baudrate or fw.baud, timeout_s=opt.timeout_s)
            self.client.on_send, self.client.on_receive = self._record("tx"), self._record("rx")
            self.client.connect(timeout_s=opt.boot_timeout_s)
            if opt.gains is not None:
                try:
                    self.client.set_pid(*opt.gains)
                except ValueError as e:
                    raise HilInputError(f"gains: {e}") from None
                core.set_gains(**dict(zip(("kp", "kd", "ki", "ko"), opt.gains, strict=True)))
            self.client.reset_encoders()
            to_ticks = SpeedToTicks(fw.encoder_cpr, fw.frame_s, carry=fw.host_carry)
            return core.drive(lambda: self._loop(core, to_ticks), sinks=self.sinks, wall0=self._perf0,
                              link=self._link_summary)
        except BaseException as e:
            self._raised = e
            raise
        finally:
            self._shutdown()

    def _loop(self, core: HostCore, to_ticks: SpeedToTicks) -> None:
        speed = self.opt.speed
        period = 1.0 / core.control_rate_hz / speed  # on the host's clock
        if self.session is not None:
            self.session.event(time.perf_counter(), {"kind": "control_start", "text": "the host loop takes over"})
        start = time.perf_counter()
        k = 0
        while True:
            left, right = self.client.read_encoders()
            # the sample's time is the request's, the very float the session records (its
            # times count from the same origin), so replay feeds the core the same number;
            # in robot time, which an emulator at --speed N runs N times faster
            t = (self.client.last_send_t - self._perf0) * speed
            out = core.on_sample(RobotSample(t, left, right), host_time_s=t)
            if out is HostCore.FINISHED:
                return
            if out is not None:
                self.client.set_speeds_ticks(*to_ticks(*out))
                core.publish(self.sinks)
            k += 1
            wait = start + k * period - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            elif -wait > period:
                self.late += 1
                now_k = int((time.perf_counter() - start) / period)  # skip the periods lost, do not bunch up
                self.skipped_periods += max(0, now_k - k)
                k = now_k

    def _shutdown(self) -> None:
        if self.client is not None:
            with contextlib.suppress(LinkFailure, HilInputError):
                self.client.set_speeds_ticks(0, 0)
            self.client.close()
        if self.session is not None:
            end_session(self.session, self._raised)  # after the last `m 0 0`, which it records

    def _link_summary(self) -> dict[str, Any]:
        lat = sorted(x * 1e3 for x in self.client.latency_s)
        n = self.core.rows
        span = self.core.log["t"][n - 1] - self.core.log["t"][0] if n > 1 else 0.0
        return {"port": self.opt.port, "dialect": DIALECT, "baud": self.client.port.baudrate,
                "transactions": len(lat), "late_periods": self.late, "skipped_periods": self.skipped_periods,
                "reply_ms_median": statistics.median(lat) if lat else None,
                "reply_ms_p99": lat[min(len(lat) - 1, int(0.99 * len(lat)))] if lat else None,
                "control_rate_hz": (n - 1) / span if span > 0 else None,
                "control_rate_hz_asked": self.core.control_rate_hz}
