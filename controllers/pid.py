"""The firmware's wheel-speed PID, discrete at the firmware rate (paper, Table 1).

    params = PIDParams(kp=0.0127, ki=0.1573, kd=0.0, dt_s=0.005)
    state = PIDState()
    duty, state = pid_step(setpoint_rad_s - measured_rad_s, state, params)

Input: the speed error e in rad/s. Output: duty u in [u_min, u_max] (the paper's
[-1, 1]; duty times supply voltage is the motor voltage). State: the integral term (in
duty units), the filtered derivative term and the previous error; returned, never
hidden. Parameters: gains in duty per rad/s (kp), per rad (ki), per rad/s^2 (kd).

u = kp e + I + D, with
- I += ki e dt, by conditional integration (clamping): the integrator does not move
  while the output is saturated and the error would drive it further in. A blocked wheel
  (the paper's hand at 70 s) then leaves I where it stood at saturation instead of
  winding up, and the robot does not lunge when the wheel is let go.
- D = kd de/dt through a first-order filter of time constant kd / (kp N), N = 10
  (backward Euler), only when kd > 0: a raw difference of quantized encoder speeds is
  all noise.
Floats for one wheel, arrays for many: the arithmetic is the same.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ._ops import clip, is_scalar


@dataclass(frozen=True)
class PIDParams:
    kp: float = 0.0127
    ki: float = 0.1573
    kd: float = 0.0
    dt_s: float = 0.005
    u_min: float = -1.0
    u_max: float = 1.0
    derivative_filter_n: float = 10.0

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd"):
            if getattr(self, name) < 0:
                raise ValueError(f"PID gain {name} must be >= 0, got {getattr(self, name)}")
        if not self.dt_s > 0:
            raise ValueError(f"PID dt_s must be > 0, got {self.dt_s}")
        if not self.u_min < self.u_max:
            raise ValueError(f"PID needs u_min < u_max, got {self.u_min} and {self.u_max}")


class PIDState(NamedTuple):
    integral: float = 0.0
    derivative: float = 0.0
    prev_error: float = 0.0


def pid_step(error, state: PIDState, p: PIDParams):
    """One PID update. Returns (u, new_state); u is saturated to [u_min, u_max]."""
    if p.kd > 0.0:
        tf = p.kd / (max(p.kp, 1e-12) * p.derivative_filter_n)
        d = (tf * state.derivative + p.kd * (error - state.prev_error)) / (tf + p.dt_s)
    else:
        d = 0.0 * error
    i_next = state.integral + p.ki * error * p.dt_s
    u_next = p.kp * error + i_next + d
    # clamping: keep the old integral where the new one would push past a limit
    if is_scalar(u_next):
        winding = (u_next > p.u_max and error > 0) or (u_next < p.u_min and error < 0)
        integral = state.integral if winding else i_next
    else:
        winding = ((u_next > p.u_max) & (error > 0)) | ((u_next < p.u_min) & (error < 0))
        integral = np.where(winding, state.integral, i_next)
    u = clip(p.kp * error + integral + d, p.u_min, p.u_max)
    return u, PIDState(integral, d, error)
