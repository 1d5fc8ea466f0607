"""The multi-rate loop: MuJoCo physics, the firmware beside it, the tracking law above it.

    sim = Simulation(load_scenario("hypotrochoid"))
    result = sim.run()
    result.log["X2"], result.metrics["lateral_error_final_m"]

Three clocks (DESIGN.md, Timing): the physics step (MJCF `<option timestep>`), the
firmware rate (encoder sampling and the wheel PIDs) and the control rate (the PC's law).
Physics divides firmware divides control, checked at construction. Per control period:
the host reads the encoder counts of the last firmware tick, dead-reckons, evaluates the
reference and the law and sends wheel setpoints to the firmware; then, per firmware tick,
disturbances act, the firmware samples quantized counts and writes motor voltages, and
MuJoCo advances `nstep` physics steps.

Sinks (`on_start(sim)`, `on_step(sim, k)`, `on_finish(sim, result)`) see the log as it
fills; Rerun logging and the HIL mirror plug in there without touching the loop. The log
is preallocated, one row per control period, columns named in `COLUMNS`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import mujoco
import numpy as np

from controllers._ops import wrap_angle
from controllers.lyapunov import LyapunovParams
from controllers.tracking import TrackingParams, TrackingState, tracking_step

from .errors import ScenarioError
from .firmware import Firmware, FirmwareConfig
from .metrics import compute_metrics
from .model import Robot, load_robot
from .plant import Plant, divides
from .scenario import Scenario

#: the timeseries, one row per control period (units in docs: README "Outputs")
COLUMNS = (
    "t", "x_ref", "y_ref", "theta_ref", "x", "y", "theta", "x_odom", "y_odom", "theta_odom",
    "X1", "X2", "X3", "rho", "path_error", "X1_ctrl", "X2_ctrl", "X3_ctrl", "V", "Vdot",
    "v1_raw", "omega1_raw", "v1", "omega1", "held", "wheel_scale",
    "wL_cmd", "wR_cmd", "wL_meas", "wR_meas", "wL_true", "wR_true",
    "duty_L", "duty_R", "volt_L", "volt_R", "current_L", "current_R",
)


class Sink(Protocol):
    def on_start(self, sim: Simulation) -> None: ...
    def on_step(self, sim: Simulation, k: int) -> None: ...
    def on_finish(self, sim: Simulation, result: Result) -> None: ...


@dataclass
class Result:
    scenario: Scenario
    log: dict[str, np.ndarray]
    metrics: dict[str, Any]
    wall_time_s: float


class Simulation:
    """One robot, one scenario. `run()` once; build a new one to run again."""

    def __init__(self, scenario: Scenario, *, sinks: Sequence[Sink] = (), robot: Robot | None = None) -> None:
        self.scenario = sc = scenario
        self.robot = robot if robot is not None else load_robot(sc.model, timestep_s=sc.physics_timestep_s)
        self.model, self.data = self.robot.model, self.robot.data
        num = self.robot.numerics
        dt = float(self.model.opt.timestep)
        fw_rate = sc.firmware_rate_hz or num["firmware_rate_hz"]
        ctl_rate = sc.control_rate_hz or num["control_rate_hz"]
        self.supply_v = num["supply_voltage_v"]
        cfg = FirmwareConfig(
            encoder_cpr=self.robot.encoder_cpr,
            rate_hz=fw_rate,
            supply_voltage_v=self.supply_v,
            watchdog_s=sc.watchdog_s or num["watchdog_s"],
            **{k: v for k, v in (("kp", sc.kp), ("ki", sc.ki), ("kd", sc.kd)) if v is not None},
        )
        self.firmware = Firmware(cfg)
        self.plant = Plant(self.robot, self.firmware, disturbances=sc.disturbances, seed=sc.seed)
        n_fw = divides(fw_rate, ctl_rate)
        if n_fw is None:
            raise ScenarioError(
                f"the control period must be a whole number of firmware periods, got {1e3 / ctl_rate:g} ms "
                f"for a {1e3 / fw_rate:g} ms firmware period"
            )
        self.timestep_s = dt
        self.firmware_rate_hz = fw_rate
        self.control_rate_hz = ctl_rate
        self.n_phys_per_tick = self.plant.n_phys_per_tick
        self.n_ticks_per_control = n_fw
        self.n_control = round(sc.duration_s * ctl_rate)
        self.tracking = tracking_params(self.robot, sc)
        self.sinks = list(sinks)
        pl = self.plant
        # the disturbance state lives on the plant; these are the same objects
        self.wheel_dof, self.wheel_geom, self.chassis_body = pl.wheel_dof, pl.wheel_geom, pl.chassis_body
        self.base_frictionloss, self.base_friction = pl.base_frictionloss, pl.base_friction
        self.voltage_factor, self.open_circuit = pl.voltage_factor, pl.open_circuit
        self.encoder_noise_std = pl.encoder_noise_std
        n = self.n_control + 1
        # one row per control period; the log's columns are views into it, so a row is
        # written with one assignment
        self.table = np.full((n, len(COLUMNS)), np.nan)
        self.log = {c: self.table[:, i] for i, c in enumerate(COLUMNS)}
        self.rows = 0
        self._ran = False

    # -- the loop ------------------------------------------------------------------

    def run(self, progress: Callable[[float], None] | None = None) -> Result:
        """Run the scenario to its end. Raises SimulationDiverged with the time."""
        if self._ran:
            raise RuntimeError("a Simulation runs once; build a new one")
        self._ran = True
        # MuJoCo prints its warnings; the user gets one line from us instead, so they are
        # collected for the run (the handler is process-wide: one run at a time)
        warnings: list[str] = []
        previous_handler = mujoco.get_mju_user_warning()
        mujoco.set_mju_user_warning(warnings.append)
        try:
            return self._run(progress, warnings)
        finally:
            mujoco.set_mju_user_warning(previous_handler)

    def _run(self, progress: Callable[[float], None] | None, warnings: list[str]) -> Result:
        sc, fw, pl = self.scenario, self.firmware, self.plant
        wall0 = time.perf_counter()
        pl.warnings = warnings
        pl.reset(sc.x0_m, sc.y0_m, sc.theta0_rad)
        rad_per_count = 2.0 * math.pi / self.robot.encoder_cpr
        traj = sc.trajectory
        tp = self.tracking
        truth = sc.pose_source == "truth"
        n_ticks = self.n_ticks_per_control
        advance = pl.advance
        # the per-period reads, inlined: the loop runs 15 000 times a 150 s run
        d = self.data
        qpos, qvel, ctrl, force = d.qpos, d.qvel, d.ctrl, d.actuator_force
        dl, dr = pl.wheel_dof
        al, ar = self.robot.left.actuator, self.robot.right.actuator
        kl, kr = float(self.robot.motor_constant[0]), float(self.robot.motor_constant[1])
        q0 = self.robot.chassis_qpos
        theta_true = yaw_prev = sc.theta0_rad
        state = TrackingState(sc.x0_m, sc.y0_m, sc.theta0_rad)
        counts_prev = fw.counts
        for s in self.sinks:
            s.on_start(self)
        table = self.table
        # with no sink reading the table live, rows go in blocks: one numpy conversion of
        # many tuples costs half of converting each row alone
        block: list[tuple] | None = [] if not self.sinks else None
        block_start = 0
        sinks = self.sinks
        rate = self.control_rate_hz
        n_control = self.n_control
        measured, duty = fw.measured_rad_s, fw.duty
        command = fw.command
        sample = traj.sample
        t = 0.0
        for k in range(n_control + 1):
            t = k / rate
            # -- the host: counts since last period -> odometry -> law -> setpoints
            cl, cr = fw.counts
            dlr = (cl - counts_prev[0]) * rad_per_count
            drr = (cr - counts_prev[1]) * rad_per_count
            counts_prev = (cl, cr)
            xt, yt, _, qw, qx, qy, qz = qpos[q0:q0 + 7].tolist()
            yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            theta_true += wrap_angle(yaw - yaw_prev)
            yaw_prev = yaw
            ref = sample(t, unwrap=False)
            sp, state = tracking_step(ref, dlr, drr, state, tp, pose_override=(xt, yt, theta_true) if truth else None)
            wl, wr = sp.w_left, sp.w_right
            command(wl, wr, now_s=t)
            law = sp.law
            # -- record this instant
            row = (
                t, ref.x, ref.y, ref.theta, xt, yt, theta_true, state.x, state.y, state.theta,
                math.nan, math.nan, math.nan, math.nan, math.nan, law.X1, law.X2, law.X3, law.V, law.Vdot,
                law.v1_raw, law.omega1_raw, law.v1, law.omega1, float(law.held), sp.wheel_scale,
                wl, wr, measured[0], measured[1],
                qvel.item(dl), qvel.item(dr), duty[0], duty[1], ctrl.item(al), ctrl.item(ar),
                force.item(al) / kl, force.item(ar) / kr,
            )
            if block is None:
                table[k] = row
                self.rows = k + 1
                for s in sinks:
                    s.on_step(self, k)
            else:
                block.append(row)
                if len(block) == 256 or k == n_control:
                    table[block_start:k + 1] = block
                    block.clear()
                    block_start = k + 1
                    self.rows = k + 1
            if progress is not None and k % 100 == 0:
                progress(t / sc.duration_s)
            if k == n_control:
                break
            # -- the robot: firmware ticks and physics until the next control instant
            advance(t, n_ticks)
        pl.stop_disturbances()
        metrics = compute_metrics(self, wall_time_s=time.perf_counter() - wall0)
        result = Result(sc, self.log, metrics, metrics["wall_time_s"])
        for s in self.sinks:
            s.on_finish(self, result)
        return result


def tracking_params(robot: Robot, sc: Scenario) -> TrackingParams:
    """The PC side's parameters for a robot and a scenario (shared by sim and HIL)."""
    num = robot.numerics
    try:
        law = LyapunovParams(K1=sc.K1, K2=sc.K2, v1_max_m_s=num["v1_max_m_s"],
                             omega1_max_rad_s=num["omega1_max_rad_s"], steering_hold=sc.steering_hold)
    except ValueError as e:
        raise ScenarioError(str(e)) from None
    return TrackingParams(wheel_radius_m=robot.wheel_radius_m, track_m=robot.track_m,
                          wheel_speed_max_rad_s=num["wheel_speed_max_rad_s"], law=law)
