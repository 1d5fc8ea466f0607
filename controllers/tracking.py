"""The PC side of the paper's Figure 2 as one block: odometry, the law, the wheel setpoints.

    params = TrackingParams(law=LyapunovParams(), wheel_radius_m=r, track_m=L,
                            wheel_speed_max_rad_s=9.9)
    state = TrackingState(x=0.0, y=0.0, theta=0.0)
    sp, state = tracking_step(ref.sample(t, unwrap=False), d_left_rad, d_right_rad, state, params)
    sp.w_left, sp.w_right        # setpoints for the firmware PIDs, rad/s

Inputs: the reference at this control instant, and the wheel angle increments (rad)
since the last step, from encoder counts (the measured wheel speeds times the period).
Outputs: `Setpoints`: the wheel speed setpoints after the curvature-keeping wheel limit,
and the law's `LawOutput`. State: the odometry pose and the law's state. Used unchanged
by `twin sim` (a function call) and by the HIL host (over serial).

`pose_override` replaces odometry with a given pose (ground truth in simulation).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

from .kinematics import inverse, limit_wheel_speeds, odometry_step
from .lyapunov import LawOutput, LawState, LyapunovParams, lyapunov_control
from .trajectories import RefSample


@dataclass(frozen=True)
class TrackingParams:
    wheel_radius_m: float
    track_m: float
    wheel_speed_max_rad_s: float
    law: LyapunovParams = field(default_factory=LyapunovParams)


class TrackingState(NamedTuple):
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    law: LawState = LawState()


class Setpoints(NamedTuple):
    w_left: float
    w_right: float
    wheel_scale: float
    law: LawOutput


def tracking_step(ref: RefSample, d_left_rad, d_right_rad, state: TrackingState, p: TrackingParams,
                  pose_override=None):
    """Dead-reckon, run the law, and turn (v1, Omega1) into limited wheel setpoints."""
    x, y, th = odometry_step(state.x, state.y, state.theta, d_left_rad, d_right_rad,
                             wheel_radius_m=p.wheel_radius_m, track_m=p.track_m)
    px, py, pth = (x, y, th) if pose_override is None else pose_override
    out, law_state = lyapunov_control(px, py, pth, ref, p.law, state.law)
    wl, wr = inverse(out.v1, out.omega1, wheel_radius_m=p.wheel_radius_m, track_m=p.track_m)
    wl, wr, scale = limit_wheel_speeds(wl, wr, p.wheel_speed_max_rad_s)
    return Setpoints(wl, wr, scale, out), TrackingState(x, y, th, law_state)
