"""Many robots at once: `mujoco.batch.Batch` physics, the firmware and the law over arrays.

    runs = BatchRun(load_scenario("hypotrochoid"), {"K1": [0.1, 0.3], "K2": [2.5, 5.0]})
    res = runs.run()
    res.metrics[1]["converged_at_s"]      # robot 1's metrics, as `twin sim` computes them
    res.log["x"][:, 1]                    # (rows, n) columns, `twin.sim.COLUMNS` names

What it is: the `twin sim` loop with every per-robot quantity an array of n. The physics
is `mujoco.batch.Batch` (bit-identical to one MjData per robot, on a thread pool); the
firmware is `BatchFirmware`, the same encoder differencing and `controllers.pid.pid_step`
as `twin.firmware.Firmware`, over arrays; the law is `controllers.tracking.tracking_step`
itself, which takes arrays. So one robot of a batch follows `twin sim` of the same
parameters (a test holds them together).

Per-robot parameters (`PARAMS`; any not given take the scenario's or the model's value):
gains `K1`, `K2`, `kp`, `ki`; the initial pose `x0_m`, `y0_m`, `theta0_rad`; and model
perturbations applied to that robot's copy of the model: `chassis_mass_kg`,
`wheel_friction` (the tires' sliding friction), `motor_resistance_ohm`, `encoder_cpr`.

Limits: scenarios with disturbances are refused (their per-robot state is not
vectorized yet); the pose source is odometry or truth as in the scenario.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, replace
from types import SimpleNamespace
from typing import Any

import mujoco
import mujoco.batch
import numpy as np

from controllers._ops import wrap_angle
from controllers.lyapunov import LawState, LyapunovParams
from controllers.pid import PIDParams, PIDState, pid_step
from controllers.tracking import TrackingParams, TrackingState, tracking_step

from .errors import ScenarioError
from .firmware import FirmwareConfig
from .metrics import compute_metrics, path_error, reference_curve
from .model import load_robot
from .plant import divides
from .scenario import Scenario
from .sim import COLUMNS

PARAMS = ("K1", "K2", "kp", "ki", "x0_m", "y0_m", "theta0_rad",
          "chassis_mass_kg", "wheel_friction", "motor_resistance_ohm", "encoder_cpr")


class BatchFirmware:
    """`twin.firmware.Firmware` for n robots: encoder speed estimates and two PIDs per
    robot, all arrays. Every robot is armed by its first command (as in `twin sim`,
    where commands never stop, so the watchdog never acts and is not modelled here)."""

    def __init__(self, n: int, *, cpr: np.ndarray, rate_hz: float, kp, ki, kd: float) -> None:
        self.k = 2.0 * math.pi / cpr * rate_hz  # rad/s per count per tick, (n,)
        self.pid = PIDParams(kp=kp, ki=ki, kd=kd, dt_s=1.0 / rate_hz)
        self.state = [PIDState(np.zeros(n), np.zeros(n), np.zeros(n)) for _ in range(2)]
        self.setpoint = [np.zeros(n), np.zeros(n)]
        self.measured = [np.zeros(n), np.zeros(n)]
        self.duty = [np.zeros(n), np.zeros(n)]
        self.counts = [np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)]
        self._prev: list[np.ndarray] | None = None
        self.armed = False

    def command(self, w_left: np.ndarray, w_right: np.ndarray) -> None:
        self.setpoint = [w_left, w_right]
        if not self.armed:
            self.armed = True
            self.state = [PIDState(*(np.zeros_like(w_left) for _ in range(3))) for _ in range(2)]

    def tick(self, counts_left: np.ndarray, counts_right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.counts = [counts_left, counts_right]
        if self._prev is None:
            self._prev = [counts_left, counts_right]
        else:
            self.measured = [(counts_left - self._prev[0]) * self.k, (counts_right - self._prev[1]) * self.k]
            self._prev = [counts_left, counts_right]
        if not self.armed:
            return self.duty[0], self.duty[1]
        for i in (0, 1):
            self.duty[i], self.state[i] = pid_step(self.setpoint[i] - self.measured[i], self.state[i], self.pid)
        return self.duty[0], self.duty[1]


@dataclass
class BatchResult:
    params: dict[str, np.ndarray]  # (n,) each, every PARAMS name
    log: dict[str, np.ndarray]  # (rows, n) each, COLUMNS names
    metrics: list[dict[str, Any]]  # one compute_metrics dictionary per robot
    wall_time_s: float
    robot_seconds: float


def _as_params(scenario: Scenario, robot, values: dict[str, Any], n: int) -> dict[str, np.ndarray]:
    unknown = set(values) - set(PARAMS)
    if unknown:
        import difflib

        name = sorted(unknown)[0]
        close = difflib.get_close_matches(name, PARAMS, n=1)
        raise ScenarioError(f"unknown batch parameter '{name}'" + (f" (did you mean '{close[0]}'?)" if close else "")
                            + f"; known: {', '.join(PARAMS)}")
    m = robot.model
    num = robot.numerics
    defaults = {
        "K1": scenario.K1, "K2": scenario.K2,
        "kp": scenario.kp if scenario.kp is not None else FirmwareConfig.kp,
        "ki": scenario.ki if scenario.ki is not None else FirmwareConfig.ki,
        "x0_m": scenario.x0_m, "y0_m": scenario.y0_m, "theta0_rad": scenario.theta0_rad,
        "chassis_mass_kg": float(m.body_mass[robot.chassis_body]),
        "wheel_friction": float(m.geom_friction[robot.left.geom, 0]),
        "motor_resistance_ohm": float(robot.motor_resistance[0]),
        "encoder_cpr": float(num["encoder_cpr"]),
    }
    out = {}
    for name in PARAMS:
        v = np.asarray(values.get(name, defaults[name]), dtype=float)
        v = np.broadcast_to(v, (n,)).astype(float) if v.ndim == 0 or v.shape == (n,) else None
        if v is None:
            raise ScenarioError(f"batch parameter '{name}' must be one value or {n} values")
        if name not in ("x0_m", "y0_m", "theta0_rad") and not np.all(v > 0):
            raise ScenarioError(f"batch parameter '{name}' must be > 0, got {v[v <= 0][0]:g}")
        out[name] = v
    out["encoder_cpr"] = np.round(out["encoder_cpr"])
    return out


class BatchRun:
    """n robots of one scenario, differing in PARAMS. `run()` once."""

    def __init__(self, scenario: Scenario, params: dict[str, Any] | None = None, *, n: int | None = None,
                 nthread: int = 0) -> None:
        if scenario.disturbances:
            raise ScenarioError("batch runs (tune, sweep) take scenarios without disturbances; "
                                f"'{scenario.name}' has {len(scenario.disturbances)}")
        params = dict(params or {})
        sizes = {np.size(v) for v in params.values() if np.ndim(v) > 0}
        if n is None:
            n = max(sizes) if sizes else 1
        self.n = n
        self.scenario = sc = scenario
        self.robot = robot = load_robot(sc.model, timestep_s=sc.physics_timestep_s)
        self.params = _as_params(sc, robot, params, n)
        num = robot.numerics
        self.firmware_rate_hz = fw_rate = sc.firmware_rate_hz or num["firmware_rate_hz"]
        self.control_rate_hz = ctl_rate = sc.control_rate_hz or num["control_rate_hz"]
        dt = float(robot.model.opt.timestep)
        n_phys, n_fw = divides(1.0 / fw_rate, dt), divides(fw_rate, ctl_rate)
        if n_phys is None or n_fw is None:
            raise ScenarioError("the timestep must divide the firmware period, and the firmware period the control "
                                "period")
        self.n_phys, self.n_fw = n_phys, n_fw
        self.timestep_s = dt
        self.n_control = round(sc.duration_s * ctl_rate)
        self.nthread = nthread or os.cpu_count() or 1

    def _batch(self) -> mujoco.batch.Batch:
        r, p, n = self.robot, self.params, self.n
        b = mujoco.batch.Batch(r.model, nsim=n, nthread=min(self.nthread, n))
        base = r.model
        if not np.all(p["chassis_mass_kg"] == base.body_mass[r.chassis_body]):
            b.expand("body_mass")[:, r.chassis_body] = p["chassis_mass_kg"]
            b.set_const()  # subtree masses and the like follow the new mass
        if not np.all(p["wheel_friction"] == base.geom_friction[r.left.geom, 0]):
            f = b.expand("geom_friction")
            f[:, r.left.geom, 0] = p["wheel_friction"]
            f[:, r.right.geom, 0] = p["wheel_friction"]
        if not np.all(p["motor_resistance_ohm"] == r.motor_resistance[0]):
            g = b.expand("actuator_gainprm")
            g[:, r.left.actuator, 0] = p["motor_resistance_ohm"]
            g[:, r.right.actuator, 0] = p["motor_resistance_ohm"]
        return b

    def run(self) -> BatchResult:
        wall0 = time.perf_counter()
        sc, r, p, n = self.scenario, self.robot, self.params, self.n
        num = r.numerics
        b = self._batch()
        b.reset(keyframe=np.full(n, r.home_key), stage=mujoco.mjtStage.mjSTAGE_NONE.value)
        qpos, qvel, ctrl, force = b.bind("qpos"), b.bind("qvel"), b.bind("ctrl"), b.bind("actuator_force")
        q0 = r.chassis_qpos
        qpos[:, q0] = p["x0_m"]
        qpos[:, q0 + 1] = p["y0_m"]
        qpos[:, q0 + 3] = np.cos(p["theta0_rad"] / 2)
        qpos[:, q0 + 4] = 0.0
        qpos[:, q0 + 5] = 0.0
        qpos[:, q0 + 6] = np.sin(p["theta0_rad"] / 2)
        b.forward()
        cpr = p["encoder_cpr"]
        counts_per_rad = cpr / (2.0 * math.pi)
        fw = BatchFirmware(n, cpr=cpr, rate_hz=self.firmware_rate_hz, kp=p["kp"], ki=p["ki"],
                           kd=sc.kd if sc.kd is not None else 0.0)
        ql, qr = r.left.qpos, r.right.qpos
        dl, dr = r.left.dof, r.right.dof
        al, ar = r.left.actuator, r.right.actuator
        kmot = r.motor_constant

        def sample_counts():
            return (np.floor(qpos[:, ql] * counts_per_rad).astype(np.int64),
                    np.floor(qpos[:, qr] * counts_per_rad).astype(np.int64))

        fw.tick(*sample_counts())
        law = LyapunovParams(K1=p["K1"], K2=p["K2"], v1_max_m_s=num["v1_max_m_s"],
                             omega1_max_rad_s=num["omega1_max_rad_s"], steering_hold=sc.steering_hold)
        tp = TrackingParams(wheel_radius_m=r.wheel_radius_m, track_m=r.track_m,
                            wheel_speed_max_rad_s=num["wheel_speed_max_rad_s"], law=law)
        state = TrackingState(p["x0_m"].copy(), p["y0_m"].copy(), p["theta0_rad"].copy(), LawState(np.zeros(n)))
        theta_true = p["theta0_rad"].copy()
        yaw_prev = p["theta0_rad"].copy()
        prev = [c.copy() for c in fw.counts]
        rad_per_count = 2.0 * math.pi / cpr
        rows = self.n_control + 1
        log = {c: np.full((rows, n), np.nan) for c in COLUMNS}
        truth = sc.pose_source == "truth"
        supply = num["supply_voltage_v"]
        traj = sc.trajectory
        for k in range(rows):
            t = k / self.control_rate_hz
            cl, cr = fw.counts
            dlr, drr = (cl - prev[0]) * rad_per_count, (cr - prev[1]) * rad_per_count
            prev = [cl, cr]
            qw, qx, qy, qz = qpos[:, q0 + 3], qpos[:, q0 + 4], qpos[:, q0 + 5], qpos[:, q0 + 6]
            yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            theta_true = theta_true + wrap_angle(yaw - yaw_prev)
            yaw_prev = yaw
            xt, yt = qpos[:, q0].copy(), qpos[:, q0 + 1].copy()
            ref = traj.sample(t, unwrap=False)
            sp, state = tracking_step(ref, dlr, drr, state, tp, pose_override=(xt, yt, theta_true) if truth else None)
            fw.command(sp.w_left, sp.w_right)
            o = sp.law
            row = {
                "t": t, "x_ref": ref.x, "y_ref": ref.y, "theta_ref": ref.theta, "x": xt, "y": yt,
                "theta": theta_true, "x_odom": state.x, "y_odom": state.y, "theta_odom": state.theta,
                "X1_ctrl": o.X1, "X2_ctrl": o.X2, "X3_ctrl": o.X3, "V": o.V, "Vdot": o.Vdot,
                "v1_raw": o.v1_raw, "omega1_raw": o.omega1_raw, "v1": o.v1, "omega1": o.omega1,
                "held": o.held, "wheel_scale": sp.wheel_scale, "wL_cmd": sp.w_left, "wR_cmd": sp.w_right,
                "wL_meas": fw.measured[0], "wR_meas": fw.measured[1], "wL_true": qvel[:, dl], "wR_true": qvel[:, dr],
                "duty_L": fw.duty[0], "duty_R": fw.duty[1], "volt_L": ctrl[:, al], "volt_R": ctrl[:, ar],
                "current_L": force[:, al] / kmot[0], "current_R": force[:, ar] / kmot[1],
            }
            for name, v in row.items():
                log[name][k] = v
            if k == rows - 1:
                break
            for _ in range(self.n_fw):
                duty_l, duty_r = fw.tick(*sample_counts())
                ctrl[:, al] = duty_l * supply
                ctrl[:, ar] = duty_r * supply
                b.step(nstep=self.n_phys)
        # every robot's path error in one KD-tree query, on the batch's threads
        poly, tree = reference_curve(sc.trajectory, sc.duration_s)
        pts = np.column_stack([log["x"].ravel(), log["y"].ravel()])
        log["path_error"][:] = path_error(pts, poly, tree=tree, workers=self.nthread).reshape(rows, n)
        metrics = []
        for i in range(n):
            view = self._view(log, i, rows)
            metrics.append(compute_metrics(view, wall_time_s=0.0))
            for c in ("theta_ref", "X1", "X2", "X3", "rho", "path_error"):  # what the metrics filled in
                log[c][:, i] = view.log[c]
        wall = time.perf_counter() - wall0
        for m in metrics:
            m["wall_time_s"] = wall
            m["real_time_factor"] = None
        return BatchResult(self.params, log, metrics, wall, n * sc.duration_s)

    def _view(self, log: dict[str, np.ndarray], i: int, rows: int) -> SimpleNamespace:
        """Robot i as compute_metrics reads a Simulation: its own columns, the shared rest."""
        p = self.params
        col = {c: np.ascontiguousarray(v[:, i]) for c, v in log.items()}
        fw = SimpleNamespace(config=SimpleNamespace(kp=float(p["kp"][i]), ki=float(p["ki"][i]),
                                                    kd=self.scenario.kd or 0.0))
        sc = replace(self.scenario, K1=float(p["K1"][i]), K2=float(p["K2"][i]))
        return SimpleNamespace(scenario=sc, log=col, rows=rows, firmware=fw, robot=self.robot,
                               timestep_s=self.timestep_s, firmware_rate_hz=self.firmware_rate_hz,
                               control_rate_hz=self.control_rate_hz)
