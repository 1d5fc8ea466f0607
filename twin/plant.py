"""The robot side of the loop: MuJoCo physics, the firmware beside it, the disturbances.

    plant = Plant(robot, firmware, disturbances=scenario.disturbances, seed=0)
    plant.reset(x0, y0, theta0)
    for j in range(n_ticks):
        plant.tick(j / firmware_rate_hz)      # disturbances, encoder sample, PIDs, physics

One `tick(t)` is one firmware period: disturbances whose window holds t act, the
firmware samples the quantized encoder counts and writes motor voltages, and MuJoCo
advances the whole number of physics steps in a firmware period (`nstep`, one call).
The same class runs in `twin sim` (under the host's law in the same process), in `twin
emulate` (behind a serial port, against the wall clock) and as the HIL shadow (fed the
setpoints the host sends). What disturbances change lives here (`voltage_factor`,
`open_circuit`, `encoder_noise_std`, friction baselines), so one scenario runs many times.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np

from controllers._ops import wrap_angle

from .errors import ScenarioError, SimulationDiverged
from .firmware import Firmware
from .model import Robot


def divides(big: float, small: float) -> int | None:
    """big / small if it is a whole number >= 1 (to 1e-6), else None."""
    n = big / small
    r = round(n)
    return r if r >= 1 and abs(n - r) < 1e-6 * max(1.0, n) else None


class Plant:
    """One robot: its MuJoCo model and data, its firmware, its disturbances."""

    def __init__(self, robot: Robot, firmware: Firmware, *, disturbances: Sequence = (), seed: int = 0) -> None:
        self.robot = robot
        self.model, self.data = robot.model, robot.data
        self.firmware = firmware
        dt = float(self.model.opt.timestep)
        fw_rate = firmware.config.rate_hz
        n_phys = divides(1.0 / fw_rate, dt)
        if n_phys is None:
            raise ScenarioError(
                f"the firmware period must be a whole number of physics steps, got {1e3 / fw_rate:g} ms "
                f"for a {dt * 1e3:g} ms step"
            )
        self.timestep_s = dt
        self.firmware_rate_hz = fw_rate
        self.n_phys_per_tick = n_phys
        r = robot
        self.wheel_dof = (r.left.dof, r.right.dof)
        self.wheel_qpos = (r.left.qpos, r.right.qpos)
        self.wheel_geom = (r.left.geom, r.right.geom)
        self.chassis_body = r.chassis_body
        self.base_frictionloss = tuple(float(self.model.dof_frictionloss[d]) for d in self.wheel_dof)
        self.base_friction = tuple(float(self.model.geom_friction[g, 0]) for g in self.wheel_geom)
        # what disturbances change; tick() reads these every period
        self.voltage_factor = [1.0, 1.0]
        self.open_circuit = [False, False]
        self.encoder_noise_std = [0.0, 0.0]
        self.rng = np.random.default_rng(seed)
        self.supply_v = firmware.config.supply_voltage_v
        self.counts_per_rad = r.encoder_cpr / (2.0 * math.pi)
        self._gear_k = (float(r.gear[0] * r.motor_constant[0]), float(r.gear[1] * r.motor_constant[1]))
        self._kmot = (float(r.motor_constant[0]), float(r.motor_constant[1]))
        self._pending = sorted(disturbances, key=lambda x: x.start_s)
        self.active: list = []
        self._warn_bad = self.data.warning[int(mujoco.mjtWarning.mjWARN_BADQACC)]
        #: MuJoCo warning texts of this run, filled by the handler `twin.sim` installs
        self.warnings: list[str] = []
        self._theta = 0.0
        self._yaw_prev = 0.0
        self._ql, self._qr = self.wheel_qpos
        self._dl, self._dr = self.wheel_dof
        self._al, self._ar = r.left.actuator, r.right.actuator
        self._fw_tick = firmware.tick
        self._step = mujoco.mj_step
        self._next_start_s = self._pending[0].start_s if self._pending else math.inf
        self._noisy = False

    def reset(self, x: float, y: float, theta: float) -> None:
        """Put the robot at a pose at rest and sample the encoders once (time 0)."""
        self.robot.reset(x, y, theta)
        self._theta = self._yaw_prev = theta
        self.firmware.tick(self.read_counts(0), self.read_counts(1), now_s=0.0)

    def read_counts(self, side: int) -> int:
        c = math.floor(self.data.qpos[self.wheel_qpos[side]] * self.counts_per_rad)
        s = self.encoder_noise_std[side]
        return c + round(self.rng.normal(0.0, s)) if s > 0.0 else c

    def tick(self, tt: float) -> None:
        """One firmware period starting at time tt (s). Raises SimulationDiverged."""
        self.advance(tt, 1)

    def advance(self, t: float, n: int) -> None:
        """n firmware periods from time t: disturbances, encoder sample, PIDs, physics.

        The loop `twin sim` runs between control instants, 30 000 periods a 150 s run:
        what it reads is bound once per call, since attribute lookups and a call per
        period would be a tenth of the Python time."""
        d, m = self.data, self.model
        qp, qvel, ctrl = d.qpos, d.qvel, d.ctrl
        ql, qr, dl, dr, al, ar = self._ql, self._qr, self._dl, self._dr, self._al, self._ar
        cpr, fw_tick, step, nstep = self.counts_per_rad, self._fw_tick, self._step, self.n_phys_per_tick
        gl, gr = self._gear_k
        # disturbances change these lists in place, so the bound names stay current
        active, oc, vf, supply = self.active, self.open_circuit, self.voltage_factor, self.supply_v
        warn, floor = self._warn_bad, math.floor
        dt = 1.0 / self.firmware_rate_hz
        for j in range(n):
            tt = t + j * dt
            if active or tt + 1e-9 >= self._next_start_s:
                self._disturb(tt)
            if self._noisy:
                cl, cr = self.read_counts(0), self.read_counts(1)
            else:
                # .item(): a Python float straight away, half the cost of indexing then converting
                cl, cr = floor(qp.item(ql) * cpr), floor(qp.item(qr) * cpr)
            duty_l, duty_r = fw_tick(cl, cr, now_s=tt)
            # an open circuit: the back-EMF voltage, so the winding carries no current
            ctrl[al] = gl * qvel.item(dl) if oc[0] else duty_l * supply * vf[0]
            ctrl[ar] = gr * qvel.item(dr) if oc[1] else duty_r * supply * vf[1]
            step(m, d, nstep=nstep)
            if warn.number > 0:
                # MuJoCo has already reset the state; the tick's time is the news
                text = self.warnings[-1].strip().rstrip(".") if self.warnings else "bad accelerations"
                raise SimulationDiverged(tt + dt, f"MuJoCo: {text}; check the timestep, gains and forces")

    def _disturb(self, tt: float) -> None:
        pending, active = self._pending, self.active
        while pending and pending[0].start_s <= tt + 1e-9:
            dist = pending.pop(0)
            dist.start(self)
            active.append(dist)
        for dist in list(active):
            if tt >= dist.end_s - 1e-9:
                dist.stop(self)
                active.remove(dist)
            else:
                dist.during(self, tt)
        self._next_start_s = pending[0].start_s if pending else math.inf
        self._noisy = bool(self.encoder_noise_std[0] or self.encoder_noise_std[1])

    def schedule(self, disturbances: Sequence) -> None:
        """Add disturbances to those pending (times on this plant's clock)."""
        self._pending = sorted([*self._pending, *disturbances], key=lambda x: x.start_s)
        self._next_start_s = self._pending[0].start_s if self._pending else math.inf

    def stop_disturbances(self) -> None:
        for dist in self.active:
            dist.stop(self)
        self.active.clear()

    # what the run reads between ticks ---------------------------------------------------

    def true_pose(self) -> tuple[float, float, float]:
        """The chassis pose (x, y in m; heading in rad, continuous across turns)."""
        q0 = self.robot.chassis_qpos
        qp = self.data.qpos
        qw, qx, qy, qz = qp[q0 + 3], qp[q0 + 4], qp[q0 + 5], qp[q0 + 6]
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        self._theta += wrap_angle(yaw - self._yaw_prev)
        self._yaw_prev = yaw
        return float(qp[q0]), float(qp[q0 + 1]), self._theta

    def wheel_speeds(self) -> tuple[float, float]:
        d = self.data
        return float(d.qvel[self.wheel_dof[0]]), float(d.qvel[self.wheel_dof[1]])

    def voltages(self) -> tuple[float, float]:
        return float(self.data.ctrl[self.robot.left.actuator]), float(self.data.ctrl[self.robot.right.actuator])

    def currents(self) -> tuple[float, float]:
        f = self.data.actuator_force
        return (float(f[self.robot.left.actuator]) / self._kmot[0],
                float(f[self.robot.right.actuator]) / self._kmot[1])
