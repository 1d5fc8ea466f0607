"""The robot's firmware: what the dsPIC runs in its timer interrupt, as one Python object.

    fw = Firmware(FirmwareConfig(encoder_cpr=6400, rate_hz=200, supply_voltage_v=12))
    fw.command(w_left, w_right, now_s=t)          # a setpoint arrives (rad/s)
    duty_l, duty_r = fw.tick(counts_l, counts_r, now_s=t)   # each firmware period

Inputs: encoder counts (integers, the quadrature counter registers) each tick, and wheel
speed setpoints whenever the host sends them. Outputs: duty per wheel in [-1, 1]; the
motor voltage is duty times the supply. State lives in the object (this is the
embedded side, with registers), and is readable: `measured_rad_s`, `duty`, `status`.

Behaviour, as the firmware would have it:
- measured speed = (count difference) / cpr * 2 pi * rate: the only view of the wheels;
- two PIDs (`controllers.pid`), one per wheel, on setpoint minus measured speed;
- a watchdog: no valid setpoint for `watchdog_s` brakes both wheels (duty 0, which on an
  H-bridge in brake mode shorts the motor) and disarms; it stays disarmed (latched)
  until the host arms it again with a command;
- the gains can change at run time (`set_gains`), the paper's reason to keep the
  firmware fixed and tune from the PC.
The same object runs in `twin sim` (called from the loop) and behind a serial port in
the HIL emulator. It imports no MuJoCo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from controllers.pid import PIDParams, PIDState, pid_step

STATUS_ARMED = 1 << 0
STATUS_WATCHDOG = 1 << 1
STATUS_SAT_LEFT = 1 << 2
STATUS_SAT_RIGHT = 1 << 3


@dataclass(frozen=True)
class FirmwareConfig:
    encoder_cpr: int = 6400
    rate_hz: float = 200.0
    supply_voltage_v: float = 12.0
    watchdog_s: float = 0.2
    kp: float = 0.0127
    ki: float = 0.1573
    kd: float = 0.0

    def __post_init__(self) -> None:
        if self.encoder_cpr <= 0:
            raise ValueError(f"encoder_cpr must be > 0, got {self.encoder_cpr}")
        for name in ("rate_hz", "supply_voltage_v", "watchdog_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"firmware {name} must be > 0, got {getattr(self, name)}")

    @property
    def pid(self) -> PIDParams:
        return PIDParams(kp=self.kp, ki=self.ki, kd=self.kd, dt_s=1.0 / self.rate_hz)


class Firmware:
    """Two wheel-speed PIDs, encoder speed estimation and a latched watchdog."""

    def __init__(self, config: FirmwareConfig) -> None:
        self.config = config
        self._pid = config.pid
        self._watchdog_s = config.watchdog_s
        self._rad_per_count_tick = 2.0 * math.pi / config.encoder_cpr * config.rate_hz
        self.reset()

    def reset(self) -> None:
        self.setpoint_rad_s = [0.0, 0.0]
        self.measured_rad_s = [0.0, 0.0]
        self.duty = [0.0, 0.0]
        self.counts = [0, 0]
        self._state = [PIDState(), PIDState()]
        self._prev_counts: list[int] | None = None
        self._last_command_s: float | None = None
        self.armed = False
        self.watchdog_tripped = False
        self.saturated = [False, False]
        self.ticks = 0

    def set_gains(self, kp: float, ki: float, kd: float) -> None:
        """New PID gains from the host; the integrators carry over (bumpless enough at
        the paper's gains, where the integral term dominates)."""
        self.config = replace(self.config, kp=kp, ki=ki, kd=kd)
        self._pid = self.config.pid

    def command(self, w_left: float, w_right: float, *, now_s: float, arm: bool = True, enable: bool = True) -> None:
        """A valid setpoint from the host: feeds the watchdog. `arm` arms a disarmed
        robot (and clears a watchdog trip); without it a disarmed robot stays disarmed,
        which is the latch. `enable=False` stops and disarms."""
        self.setpoint_rad_s[0] = w_left
        self.setpoint_rad_s[1] = w_right
        self._last_command_s = now_s
        if not enable:
            self._disarm()
        elif arm and not self.armed:
            self.armed = True
            self.watchdog_tripped = False
            self._state = [PIDState(), PIDState()]

    def _disarm(self) -> None:
        self.armed = False
        self.duty[0] = self.duty[1] = 0.0
        self._state = [PIDState(), PIDState()]

    def tick(self, counts_left: int, counts_right: int, *, now_s: float) -> tuple[float, float]:
        """One timer interrupt: sample encoders, run the PIDs, return the duties."""
        self.ticks += 1
        counts = self.counts
        counts[0] = counts_left
        counts[1] = counts_right
        prev = self._prev_counts
        if prev is None:
            self._prev_counts = [counts_left, counts_right]
        else:
            k = self._rad_per_count_tick
            meas = self.measured_rad_s
            meas[0] = (counts_left - prev[0]) * k
            meas[1] = (counts_right - prev[1]) * k
            prev[0] = counts_left
            prev[1] = counts_right
        if self.armed and (self._last_command_s is None or now_s - self._last_command_s > self._watchdog_s):
            self.watchdog_tripped = True
            self._disarm()
        if not self.armed:
            return 0.0, 0.0
        p, st, sp, meas = self._pid, self._state, self.setpoint_rad_s, self.measured_rad_s
        ul, st[0] = pid_step(sp[0] - meas[0], st[0], p)
        ur, st[1] = pid_step(sp[1] - meas[1], st[1], p)
        duty, sat = self.duty, self.saturated
        duty[0], duty[1] = ul, ur
        sat[0] = ul >= p.u_max or ul <= p.u_min
        sat[1] = ur >= p.u_max or ur <= p.u_min
        return ul, ur

    @property
    def last_command_s(self) -> float | None:
        """When the last valid setpoint arrived (s), or None: what the watchdog counts from."""
        return self._last_command_s

    @property
    def status(self) -> int:
        """Status bits as the telemetry frame carries them."""
        return (
            (STATUS_ARMED if self.armed else 0)
            | (STATUS_WATCHDOG if self.watchdog_tripped else 0)
            | (STATUS_SAT_LEFT if self.saturated[0] else 0)
            | (STATUS_SAT_RIGHT if self.saturated[1] else 0)
        )
