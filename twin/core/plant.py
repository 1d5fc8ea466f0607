"""The robot side of the loop, for one robot or N: MuJoCo physics, the firmware, the disturbances.

    plant = Plant(robot, firmware, disturbances=scenario.disturbances, seed=0)        # one robot
    plant = Plant(robot, firmware_n, disturbances=..., n=64, model_params={...})      # a batch
    plant.reset(x0, y0, theta0)
    plant.advance_steps(n)        # n physics steps, firmware ticks wherever they fall

A firmware tick (every `steps_per_tick` physics steps, the firmware's `period_s`) is:
disturbances whose window holds its time act, the firmware samples the quantized encoder
counts and writes a duty per wheel, the plant applies duty x supply (x a motor fault's
voltage factor, or the back-EMF for an open circuit) to the `dcmotor` actuators; MuJoCo
then advances to the next tick or the end of the call, whichever comes first. So the
firmware's period need not divide the host's (ROSArduinoBridge's 33 ms PID under a 10 Hz
host): every clock is a whole number of physics steps.

One robot (`n=None`) runs on an `MjData` with `mj_step` and Python floats: the fast path
of `twin sim`, which binds what it reads once per call. N robots run on
`mujoco.batch.Batch` (bit-identical to one MjData per robot) with the same firmware class
over arrays; per-robot model parameters (`model_params`: mass, tire friction, motor
resistance) are expanded fields of the batch. Either way disturbances see the same
`twin.core.disturbances.Target` attributes, with a leading robot axis in a batch. The same
class runs in `twin sim`, the batch, `twin emulate` and the HIL shadow.

Over 400 lines: one class, whose loop for one robot and for N stand side by side so that
they read as the one arithmetic they are.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np

from controllers._ops import wrap_angle
from twin.core import compiled
from twin.core.compiled import DIVERGED, DONE
from twin.core.config import divides
from twin.core.model import Robot
from twin.errors import ScenarioError, SimulationDiverged

_TWO_PI = 2.0 * math.pi

#: model fields a batch may vary per robot, and what each writes
MODEL_PARAMS = ("chassis_mass_kg", "wheel_friction", "motor_resistance_ohm")


class Plant:
    """One robot (`n=None`) or N robots: model, data, firmware, disturbances."""

    def __init__(self, robot: Robot, firmware: Any, *, disturbances: Sequence = (), seed: int = 0,
                 n: int | None = None, model_params: dict[str, np.ndarray] | None = None,
                 nthread: int = 1) -> None:
        """Long: it binds, once, every id, index and constant the per-tick loops read, one assignment each."""
        self.robot = robot
        self.model = m = robot.model
        self.firmware = firmware
        self.n = n
        if (firmware.n is None) != (n is None) or (n is not None and firmware.n != n):
            raise ValueError(f"the firmware is for {firmware.n} robots and the plant for {n}")
        dt = float(m.opt.timestep)
        period = firmware.config.period_s
        steps = divides(period, dt)
        if steps is None:
            raise ScenarioError(
                f"the firmware period must be a whole number of physics steps, got {period * 1e3:g} ms "
                f"for a {dt * 1e3:g} ms step"
            )
        self.timestep_s = dt
        self.firmware_period_s = period
        self.firmware_rate_hz = 1.0 / period
        self.steps_per_tick = steps
        r = robot
        self.wheel_dof = (r.left.dof, r.right.dof)
        self.wheel_qpos = (r.left.qpos, r.right.qpos)
        self.wheel_geom = (r.left.geom, r.right.geom)
        self.chassis_body = r.chassis_body
        if n is None:
            self.data = d = robot.data
            self.batch = None
            self.qpos, self.qvel, self.ctrl, self.actuator_force = d.qpos, d.qvel, d.ctrl, d.actuator_force
            self.xfrc_applied, self.geom_xpos = d.xfrc_applied, d.geom_xpos
            self.dof_frictionloss, self.geom_friction = m.dof_frictionloss, m.geom_friction
        else:
            self.data = None
            self.batch = b = self._make_batch(n, model_params or {}, nthread)
            self.qpos, self.qvel, self.ctrl = b.bind("qpos"), b.bind("qvel"), b.bind("ctrl")
            self.actuator_force, self.xfrc_applied = b.bind("actuator_force"), b.bind("xfrc_applied")
            self.geom_xpos = b.bind("geom_xpos")
            self.dof_frictionloss, self.geom_friction = b.expand("dof_frictionloss"), b.expand("geom_friction")
        # the values disturbances restore: per wheel, a float or (N,)
        self.base_frictionloss = tuple(self.dof_frictionloss[..., d].copy() for d in self.wheel_dof)
        self.base_friction = tuple(self.geom_friction[..., g, 0].copy() for g in self.wheel_geom)
        if n is None:
            self.base_frictionloss = tuple(float(v) for v in self.base_frictionloss)
            self.base_friction = tuple(float(v) for v in self.base_friction)
        # what disturbances change; the tick reads these every period. Change them only from
        # a disturbance's start, during or stop: the plant copies them to its compiled loop
        # after those (_sync_compiled), not at each of its calls
        self.voltage_factor: list[Any] = [1.0, 1.0]
        self.open_circuit: list[Any] = [False, False]
        self.encoder_noise_std: list[Any] = [0.0, 0.0]
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.supply_v = firmware.config.supply_voltage_v
        self.counts_per_rad = firmware.config.encoder_cpr / (2.0 * math.pi)
        if n is None:
            self.counts_per_rad = float(self.counts_per_rad)
        self._gear_k = (float(r.gear[0] * r.motor_constant[0]), float(r.gear[1] * r.motor_constant[1]))
        self._kmot = (float(r.motor_constant[0]), float(r.motor_constant[1]))
        self._pending = sorted(disturbances, key=lambda x: x.start_s)
        self.active: list = []
        self._warn_bad = self.data.warning[int(mujoco.mjtWarning.mjWARN_BADQACC)] if n is None else None
        #: MuJoCo warning texts of this run, filled by the handler `twin.core.sim` installs
        self.warnings: list[str] = []
        self._theta: Any = 0.0
        self._yaw_prev: Any = 0.0
        self._ql, self._qr = self.wheel_qpos
        self._dl, self._dr = self.wheel_dof
        self._al, self._ar = r.left.actuator, r.right.actuator
        self._q0 = r.chassis_qpos
        self._next_start_s = self._pending[0].start_s if self._pending else math.inf
        self._noisy = False
        #: physics steps taken since reset, and the tick count
        self.step_count = 0
        self.ticks = 0
        self._bind_compiled()

    def _make_batch(self, n: int, params: dict[str, np.ndarray], nthread: int) -> mujoco.batch.Batch:
        import mujoco.batch

        r = self.robot
        base = r.model
        unknown = set(params) - set(MODEL_PARAMS)
        if unknown:
            raise ValueError(f"unknown model parameter {sorted(unknown)[0]!r}; known: {', '.join(MODEL_PARAMS)}")
        # the shared pool of MjData (not persistent=True): one MjData per robot stepped the
        # 64-robot batch slower on a quiet machine (twin bench's batch_over_raw; the figures
        # are in the commit that chose this)
        b = mujoco.batch.Batch(base, nsim=n, nthread=max(1, min(nthread, n)))
        mass = params.get("chassis_mass_kg")
        if mass is not None and not np.all(mass == base.body_mass[r.chassis_body]):
            b.expand("body_mass")[:, r.chassis_body] = mass
            b.set_const()  # subtree masses and the like follow the new mass
        fr = params.get("wheel_friction")
        if fr is not None and not np.all(fr == base.geom_friction[r.left.geom, 0]):
            f = b.expand("geom_friction")
            f[:, r.left.geom, 0] = fr
            f[:, r.right.geom, 0] = fr
        res = params.get("motor_resistance_ohm")
        if res is not None and not np.all(res == r.motor_resistance[0]):
            g = b.expand("actuator_gainprm")
            g[:, r.left.actuator, 0] = res
            g[:, r.right.actuator, 0] = res
        return b

    # -- reset and the encoders ---------------------------------------------------------

    def reset(self, x: Any, y: Any, theta: Any) -> None:
        """Put the robot(s) at a pose at rest and sample the encoders once (time 0)."""
        if self.n is None:
            self.robot.reset(x, y, theta)
        else:
            b, r, q0 = self.batch, self.robot, self._q0
            b.reset(keyframe=np.full(self.n, r.home_key), stage=mujoco.mjtStage.mjSTAGE_NONE.value)
            qpos = self.qpos
            qpos[:, q0] = x
            qpos[:, q0 + 1] = y
            qpos[:, q0 + 3] = np.cos(np.asarray(theta) / 2)
            qpos[:, q0 + 4] = 0.0
            qpos[:, q0 + 5] = 0.0
            qpos[:, q0 + 6] = np.sin(np.asarray(theta) / 2)
            b.forward()
            theta = np.broadcast_to(np.asarray(theta, dtype=float), (self.n,)).copy()
        self._theta = self._yaw_prev = theta
        self.step_count = 0
        self.ticks = 0
        # the firmware's first sample at power-up: its counter baseline, before the first
        # timer tick at time 0 (which then measures speed 0)
        self.firmware.tick(self.read_counts(0), self.read_counts(1), now_s=0.0)

    def place(self, x: float, y: float, theta: float) -> None:
        """Move one robot's chassis to a pose on the floor, its wheels and its motion kept:
        a shadow put back on the robot's own pose (after a reboot lost the robot's counts)."""
        assert self.n is None, "place() moves one robot"
        q0, qp = self._q0, self.qpos
        qp[q0], qp[q0 + 1] = x, y
        qp[q0 + 3], qp[q0 + 4], qp[q0 + 5], qp[q0 + 6] = math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)
        mujoco.mj_kinematics(self.model, self.data)
        self._theta = theta
        self._yaw_prev = math.atan2(math.sin(theta), math.cos(theta))

    def read_counts(self, side: int) -> Any:
        """The quadrature counter of one wheel now (with encoder noise, if a disturbance adds it)."""
        if self.n is None:
            c = math.floor(self.qpos[self.wheel_qpos[side]] * self.counts_per_rad)
            s = self.encoder_noise_std[side]
            return c + round(self.rng.normal(0.0, s)) if s > 0.0 else c
        c = np.floor(self.qpos[:, self.wheel_qpos[side]] * self.counts_per_rad).astype(np.int64)
        s = self.encoder_noise_std[side]
        if np.any(np.asarray(s) > 0.0):
            # every robot draws what a single run of the same seed would (one generator
            # each, seeded alike): robot i of a noisy batch is still `twin sim`
            c = c + np.array([round(g.normal(0.0, si)) if si > 0 else 0
                              for g, si in zip(self._rngs, np.broadcast_to(s, (self.n,)), strict=True)])
        return c

    @property
    def _rngs(self) -> list[np.random.Generator]:
        if not hasattr(self, "_rng_list"):
            self._rng_list = [np.random.default_rng(self.seed) for _ in range(self.n or 1)]
        return self._rng_list

    # -- stepping -------------------------------------------------------------------------

    def tick(self) -> None:
        """One firmware period from a tick boundary, on the plant's own clock (its step
        count). Raises SimulationDiverged."""
        self.advance_steps(self.steps_per_tick)

    def advance_ticks(self, n: int) -> None:
        """n firmware periods from a tick boundary, on the plant's own clock."""
        self.advance_steps(n * self.steps_per_tick)

    def advance_steps(self, n_steps: int) -> None:
        """n physics steps, with a firmware tick at every multiple of `steps_per_tick`."""
        if self.n is None:
            self._advance_float(n_steps)
        else:
            self._advance_array(n_steps)

    def _bind_compiled(self) -> None:
        """The compiled plant (`twin.core.compiled`) for one robot whose firmware has a C tick;
        else `_compiled` stays None and every tick runs in Python."""
        self._compiled = self._kbatch = self._kbref = self._kbstate = None
        fw = self.firmware
        # the tick the C one stands in for: a tick wrapped or replaced later (twin bench
        # records the duties so) keeps the compiled plant off, as it would not call it
        self._ktick = fw.tick
        name = getattr(fw, "C_TICK", None)
        lib = compiled.load() if name is not None else None
        # asked only with a library at hand: asking moves a firmware's state into C memory
        state = getattr(fw, "c_state", None) if lib is not None else None
        if state is None:
            return
        if self.n is not None:
            self._bind_compiled_batch(lib, name, state)
            return
        # the config's constants, copied once: nothing changes them after construction
        ks = self._kstate = compiled.PlantState()
        ks.m, ks.d, ks.fw = self.model._address, self.data._address, ctypes.addressof(state)
        ks.tick = compiled.tick_address(lib, name)
        ks.counts_per_rad, ks.supply_v, ks.period_s = self.counts_per_rad, self.supply_v, self.firmware_period_s
        ks.gear_k[0], ks.gear_k[1] = self._gear_k
        ks.steps_per_tick = self.steps_per_tick
        ks.qpos_l, ks.qpos_r, ks.dof_l, ks.dof_r, ks.act_l, ks.act_r = (
            self._ql, self._qr, self._dl, self._dr, self._al, self._ar)
        self._kref = ctypes.byref(ks)
        self._compiled = lib.tw_advance
        self._c_state_owner = state  # the struct's owner: the address above stays valid
        self._sync_compiled()

    def _bind_compiled_batch(self, lib: Any, name: str, state: Any) -> None:
        qpos, ctrl = self.qpos, self.ctrl
        # the batch's state rows: qpos and ctrl are views of the same (N, nstate) rows
        rows_ok = (qpos.strides[0] == ctrl.strides[0] and qpos.strides[1] == ctrl.strides[1] == 8
                   and qpos.dtype == ctrl.dtype == np.float64 and ctrl.flags.writeable)
        if not rows_ok or np.ndim(self.supply_v) != 0:
            return
        kb = self._kbstate = compiled.BatchState()
        self._kcpr = np.ascontiguousarray(np.broadcast_to(self.counts_per_rad, (self.n,)), dtype=np.float64)
        kb.fw, kb.fw_size = ctypes.addressof(state), ctypes.sizeof(state._type_)
        kb.tick = compiled.tick_address(lib, name)
        kb.qpos, kb.ctrl, kb.counts_per_rad = qpos.ctypes.data, ctrl.ctypes.data, self._kcpr.ctypes.data
        kb.supply_v, kb.n, kb.row = float(self.supply_v), self.n, qpos.strides[0] // 8
        kb.qpos_l, kb.qpos_r, kb.act_l, kb.act_r = self._ql, self._qr, self._al, self._ar
        self._kbref = ctypes.byref(kb)
        self._kbatch = lib.tw_batch_tick
        self._c_state_owner = state
        self._sync_compiled()

    def use_compiled(self, on: bool) -> None:
        """Run the compiled plant where it can (the default where it loads), or never."""
        if on:
            self._bind_compiled()
        else:
            self._compiled = self._kbatch = None

    def _sync_compiled(self) -> None:
        """What disturbances change, copied to the compiled plant's struct: called where
        they change it, not at each of its calls."""
        vf, oc = self.voltage_factor, self.open_circuit
        if self._compiled is not None:
            ks = self._kstate
            ks.vf[0], ks.vf[1], ks.open_circuit[0], ks.open_circuit[1] = vf[0], vf[1], oc[0], oc[1]
            ks.next_start_s = self._next_start_s
        if self._kbatch is not None:
            # the batch's C tick applies duty x supply: every robot's wheels whole
            self._kb_plain = all(np.ndim(x) == 0 for x in (*vf, *oc)) and vf == [1.0, 1.0] and not any(oc)

    def _advance_float(self, n_steps: int) -> None:
        """The loop `twin sim` runs between control instants, 30 000 ticks a 150 s run.
        The compiled plant takes it where it can: no disturbance acting, no encoder noise
        (and it hands back the tick where one starts). The Python loop below is the same
        arithmetic; what it reads is bound once per call, not looked up each tick."""
        if (self._compiled is not None and not self.active and not self._noisy and n_steps <= compiled.MAX_STEPS
                and self.firmware.tick is self._ktick):
            ks, end = self._kstate, self.step_count + n_steps
            ks.step_count, ks.ticks = self.step_count, self.ticks
            # int(): without argtypes ctypes converts a Python int only (not numpy's)
            status = self._compiled(self._kref, int(n_steps))
            self.step_count, self.ticks = ks.step_count, ks.ticks
            if status == DONE:
                return
            if status == DIVERGED:
                self._diverged()
            n_steps = end - self.step_count  # a disturbance's tick: Python takes it from here
        m, d = self.model, self.data
        qp, qvel, ctrl = self.qpos, self.qvel, self.ctrl
        ql, qr, dl, dr, al, ar = self._ql, self._qr, self._dl, self._dr, self._al, self._ar
        cpr, fw_tick, step, spt = self.counts_per_rad, self.firmware.tick, mujoco.mj_step, self.steps_per_tick
        gl, gr = self._gear_k
        # disturbances change these lists in place, so the bound names stay current
        active, oc, vf, supply = self.active, self.open_circuit, self.voltage_factor, self.supply_v
        warn, floor = self._warn_bad, math.floor
        period = self.firmware_period_s
        s, end, tick = self.step_count, self.step_count + n_steps, self.ticks
        while s < end:
            if s == tick * spt:
                tt = tick * period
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
                tick += 1
            k = min(tick * spt, end) - s
            step(m, d, nstep=k)
            s += k
            if warn.number > 0:
                self.step_count, self.ticks = s, tick
                self._diverged()
        self.step_count, self.ticks = s, tick

    def _diverged(self) -> None:
        # MuJoCo has already reset the state; the step's time is the news
        text = self.warnings[-1].strip().rstrip(".") if self.warnings else "bad accelerations"
        raise SimulationDiverged(self.step_count * self.timestep_s,
                                 f"MuJoCo: {text}; check the timestep, gains and forces")

    def _advance_array(self, n_steps: int) -> None:
        b = self.batch
        qvel, ctrl = self.qvel, self.ctrl
        dl, dr, al, ar = self._dl, self._dr, self._al, self._ar
        gl, gr = self._gear_k
        oc, vf, supply, fw = self.open_circuit, self.voltage_factor, self.supply_v, self.firmware
        spt, period = self.steps_per_tick, self.firmware_period_s
        kb, kbref, kbs = self._kbatch, self._kbref, self._kbstate
        if fw.tick is not self._ktick:
            kb = None
        s, end = self.step_count, self.step_count + n_steps
        while s < end:
            if s == self.ticks * spt:
                tt = self.ticks * period
                if self.active or tt + 1e-9 >= self._next_start_s:
                    self._disturb(tt)
                if kb is not None and not self.active and not self._noisy and self._kb_plain:
                    kbs.now_s = tt
                    kb(kbref)  # the same tick in C for every robot (twin/core/csrc/plant.c)
                else:
                    duty_l, duty_r = fw.tick(self.read_counts(0), self.read_counts(1), now_s=tt)
                    ctrl[:, al] = np.where(oc[0], gl * qvel[:, dl], duty_l * supply * vf[0])
                    ctrl[:, ar] = np.where(oc[1], gr * qvel[:, dr], duty_r * supply * vf[1])
                self.ticks += 1
            k = min(self.ticks * spt, end) - s
            try:
                b.step(nstep=k)
            except mujoco.batch.SimulationError as e:
                raise SimulationDiverged((s + k) * self.timestep_s, f"MuJoCo: {e}") from None
            s += k
            self.step_count = s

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
        self._noisy = bool(np.any(self.encoder_noise_std[0]) or np.any(self.encoder_noise_std[1]))
        self._sync_compiled()

    def schedule(self, disturbances: Sequence) -> None:
        """Add disturbances to those pending (times on this plant's clock)."""
        self._pending = sorted([*self._pending, *disturbances], key=lambda x: x.start_s)
        self._next_start_s = self._pending[0].start_s if self._pending else math.inf
        self._sync_compiled()

    def stop_disturbances(self) -> None:
        for dist in self.active:
            dist.stop(self)
        self.active.clear()
        self._sync_compiled()

    # -- what the run reads between ticks ---------------------------------------------------

    def true_pose(self) -> tuple[Any, Any, Any]:
        """The chassis pose (x, y in m; heading in rad, continuous across turns)."""
        q0 = self._q0
        if self.n is None:
            xt, yt, _, qw, qx, qy, qz = self.qpos[q0:q0 + 7].tolist()
            yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        else:
            qp = self.qpos
            qw, qx, qy, qz = qp[:, q0 + 3], qp[:, q0 + 4], qp[:, q0 + 5], qp[:, q0 + 6]
            yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            xt, yt = qp[:, q0].copy(), qp[:, q0 + 1].copy()
        self._theta = self._theta + wrap_angle(yaw - self._yaw_prev)
        self._yaw_prev = yaw
        return xt, yt, self._theta

    def readings(self) -> tuple[Any, ...]:
        """(x, y, theta, wheel speed L, R, voltage L, R, current L, R): what a control
        period records of the plant, in one call (the sim reads it 15 000 times a run)."""
        if self.n is not None:
            return (*self.true_pose(), *self.wheel_speeds(), *self.voltages(), *self.currents())
        q0 = self._q0
        xt, yt, _, qw, qx, qy, qz = self.qpos[q0:q0 + 7].tolist()
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        # wrap_angle written out for a float (its scalar-or-array dispatch was a third of
        # this call): the same operations, so the same heading to the bit
        a = yaw - self._yaw_prev
        self._theta += a - _TWO_PI * math.floor((a + math.pi) / _TWO_PI)
        self._yaw_prev = yaw
        qv, c, f = self.qvel, self.ctrl, self.actuator_force
        al, ar = self._al, self._ar
        return (xt, yt, self._theta, qv.item(self._dl), qv.item(self._dr), c.item(al), c.item(ar),
                f.item(al) / self._kmot[0], f.item(ar) / self._kmot[1])

    def wheel_speeds(self) -> tuple[Any, Any]:
        q = self.qvel
        if self.n is None:
            return q.item(self._dl), q.item(self._dr)
        return q[:, self._dl].copy(), q[:, self._dr].copy()

    def voltages(self) -> tuple[Any, Any]:
        c = self.ctrl
        if self.n is None:
            return c.item(self._al), c.item(self._ar)
        return c[:, self._al].copy(), c[:, self._ar].copy()

    def currents(self) -> tuple[Any, Any]:
        f = self.actuator_force
        if self.n is None:
            return f.item(self._al) / self._kmot[0], f.item(self._ar) / self._kmot[1]
        return f[:, self._al] / self._kmot[0], f[:, self._ar] / self._kmot[1]
