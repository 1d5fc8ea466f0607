"""The paper's firmware: what the dsPIC runs in its timer interrupt, for one robot or N.

    fw = DsPicFirmware(DsPicConfig(encoder_cpr=6400, rate_hz=200, supply_voltage_v=12, watchdog_s=0.2))
    fw.command(w_left, w_right, now_s=t)          # a setpoint arrives (rad/s)
    duty_l, duty_r = fw.tick(counts_l, counts_r, now_s=t)   # each firmware period

Inputs: encoder counts (integers, the quadrature counter registers) each tick, and wheel
speed setpoints whenever the host sends them. Outputs: duty per wheel in [-1, 1]; the
motor voltage is duty times the supply. State lives in the object (this is the
embedded side, with registers), and is readable: `measured_rad_s`, `duty`, `armed`,
`watchdog_tripped`, `saturated`. With `n=None` every value is a Python float or bool;
with `n=N` each is a numpy array of N robots, computed by the same expressions
(`controllers.pid.pid_step` takes both), so robot i of a batch equals a single run to
the last bit. The arithmetic is the C firmware's (firmware/core/fw.c): float32, each
operation rounded in the same order, so this and the firmware a robot is flashed with
give the same duties to the bit (tests/test_firmware_c.py compares them state for
state); the state's doubles hold those float32 values exactly.

Behaviour, as the firmware would have it:
- measured speed = (count difference) / cpr * 2 pi * rate: the only view of the wheels;
- two PIDs (`controllers.pid`), one per wheel, on setpoint minus measured speed;
- a watchdog: no valid setpoint for more than `watchdog_s` (in whole microseconds, as the C
  core counts) brakes both wheels (duty 0, which on an H-bridge in brake mode shorts the
  motor) and disarms; it stays disarmed (latched)
  until the host arms it again with a command;
- the gains can change at run time (`set_gains`), the paper's reason to keep the
  firmware fixed and tune from the PC.
The same object runs in `twin sim`, the batch, behind a serial port in the HIL
emulator, and as the HIL shadow's firmware. It imports no MuJoCo.
"""

from __future__ import annotations

import ctypes
import math
from array import array
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import numpy as np

from controllers.pid import PIDParams, PIDState, pid_step

from ..kernel import DsPicState
from .base import LastCountsDriver


@dataclass(frozen=True)
class DsPicConfig:
    """The gains default to the paper's Table 1; the physical and timing fields have no
    default here: they are the model's numerics (encoder_cpr, rate_hz, supply_voltage_v,
    watchdog_s in the MJCF), which `twin.firmwares.resolve_config` fills in."""

    kind: ClassVar[str] = "dspic"
    #: what a scenario's value must be (twin.scenario checks, naming the key)
    CHECKS: ClassVar[dict[str, str]] = {"encoder_cpr": "positive_int", "rate_hz": "positive",
                                        "supply_voltage_v": "positive", "watchdog_s": "positive",
                                        "kp": "nonneg", "ki": "nonneg", "kd": "nonneg"}
    encoder_cpr: int
    rate_hz: float
    supply_voltage_v: float
    watchdog_s: float
    kp: float = 0.0127
    ki: float = 0.1573
    kd: float = 0.0

    def __post_init__(self) -> None:
        if np.any(np.asarray(self.encoder_cpr) <= 0):
            raise ValueError(f"encoder_cpr must be > 0, got {self.encoder_cpr}")
        for name in ("rate_hz", "supply_voltage_v", "watchdog_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"firmware {name} must be > 0, got {getattr(self, name)}")
        for name in ("kp", "ki", "kd"):
            if np.any(np.asarray(getattr(self, name)) < 0):
                raise ValueError(f"firmware {name} must be >= 0, got {getattr(self, name)}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def pid(self) -> PIDParams:
        """The PID's parameters as the firmware holds them: float32, dt = 1.0f / rate
        (firmware/core/fw.c's fw_init). Gains may be arrays, one per robot of a batch."""
        return PIDParams(kp=_f32(self.kp), ki=_f32(self.ki), kd=_f32(self.kd), dt_s=F32(1.0) / F32(self.rate_hz))


F32 = np.float32
#: 2 pi as the C firmware's float literal (FW_TWO_PI) rounds it
TWO_PI_F32 = F32(2.0 * math.pi)


def _f32(x: Any) -> Any:
    """A float32 scalar, or a float32 array for one value per robot."""
    return F32(x) if np.ndim(x) == 0 else np.asarray(x, dtype=np.float32)


def rad_per_count_tick(encoder_cpr: Any, rate_hz: float) -> Any:
    """One count in one firmware period, as rad/s: 2 pi / cpr * rate, in that order and in
    float32 (firmware/core/fw.c's fw_init)."""
    return TWO_PI_F32 / _f32(encoder_cpr) * F32(rate_hz)



class _PyState:
    """`DsPicState`'s fields as Python values: a firmware's one-robot state until a
    compiled plant asks for it (`DsPicFirmware.kernel_state`), and for good where none
    runs (no C compiler, `TWIN_KERNEL=python`): the Python tick reads a slot or a list
    for a third of what a ctypes field read costs it."""

    __slots__ = tuple(name for name, _ in DsPicState._fields_)

    def __init__(self) -> None:
        for name, length, zero in _ZEROS:
            setattr(self, name, [zero] * length if length else zero)

    def zero(self) -> None:
        """Every field zero, the lists in place (callers keep them)."""
        for name, length, zero in _ZEROS:
            if length:
                getattr(self, name)[:] = [zero] * length
            else:
                setattr(self, name, zero)

    def to_struct(self) -> DsPicState:
        c = DsPicState()
        for name, length, _ in _ZEROS:
            if length:
                getattr(c, name)[:] = getattr(self, name)
            else:
                setattr(c, name, getattr(self, name))
        return c


#: each DsPicState field: its name, its length (0 for a scalar) and its zero value
_ZEROS = [(name, getattr(t, "_length_", 0), (t._type_ if issubclass(t, ctypes.Array) else t)().value)
          for name, t in DsPicState._fields_]


class _InState:
    """A firmware attribute that lives in the C state: for one robot a field of `_c` (a
    `twin.kernel.DsPicState`), for N a column of `_v` (the numpy view of N of them). Reads
    of N robots' values are copies, so that a caller keeping one does not see it change;
    `scalar` fields (the tick count) read as robot 0's, the same for every robot."""

    def __init__(self, field: str, *, scalar: bool = False) -> None:
        self.field = field
        self.scalar = scalar

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        c = obj._c
        if c is not None:
            return getattr(c, self.field)
        col = obj._v[self.field]
        return int(col[0]) if self.scalar else col.copy()

    def __set__(self, obj: Any, value: Any) -> None:
        c = obj._c
        if c is not None:
            setattr(c, self.field, value)
        else:
            obj._v[self.field] = value


class DsPicFirmware:
    """Two wheel-speed PIDs, encoder speed estimation and a latched watchdog.

    The state lives in C structs (`twin.kernel.DsPicState`, one per robot), which this
    class's Python ticks and the compiled plant's C tick (twin/csrc/plant.c) both work on
    in place; one robot's stays in Python objects with the same fields until a compiled
    plant asks for it. `counts`, `measured_rad_s`, `duty`, `saturated` and
    `setpoint_rad_s` are two-element views of it: live, so bind them once (after the
    plant is built) and copy what you keep."""

    kind: ClassVar[str] = "dspic"
    #: the compiled plant's tick for this firmware (twin/csrc/plant.c)
    KERNEL_TICK: ClassVar[str] = "tw_dspic_tick"

    armed = _InState("armed")
    watchdog_tripped = _InState("tripped")
    ticks = _InState("ticks", scalar=True)

    def __init__(self, config: DsPicConfig, *, n: int | None = None) -> None:
        self.config = config
        self.n = n
        self._c: DsPicState | _PyState | None = None
        self._cn: ctypes.Array | None = None
        self._v: np.ndarray | None = None
        self._pid = config.pid
        # integer microseconds, as the C core and the protocol count them: float seconds
        # made (k + 40) * 5 ms - k * 5 ms exceed 0.2 s for two k in five, a tick early
        self._watchdog_us = round(config.watchdog_s * 1e6)
        self._rad_per_count_tick = rad_per_count_tick(config.encoder_cpr, config.rate_hz)
        self.tick = self._tick_float if n is None else self._tick_array
        self._f32 = array("f", (0.0, 0.0))
        self.reset()

    def reset(self) -> None:
        """Power-up: every field zero. In place (a reboot), since the compiled plant holds
        the state's address and callers hold the views."""
        if self.n is None:
            c = self._c
            if c is None:
                self._c = c = _PyState()
            elif isinstance(c, _PyState):
                c.zero()
            else:
                ctypes.memset(ctypes.addressof(c), 0, ctypes.sizeof(c))
            c.rad_per_count_tick = float(self._rad_per_count_tick)
            c.watchdog_us = self._watchdog_us
            self._params_to_state()
            self._bind_views()
            return
        cn = self._cn
        if cn is None:
            self._cn = cn = (DsPicState * self.n)()
        else:
            ctypes.memset(ctypes.addressof(cn), 0, ctypes.sizeof(cn))
        v = self._v = np.ctypeslib.as_array(cn)
        v["rad_per_count_tick"] = self._rad_per_count_tick
        v["watchdog_us"] = self._watchdog_us
        self._params_to_state()
        sp, meas, duty, counts, sat = ([v[f][:, 0], v[f][:, 1]] for f in ("sp", "meas", "duty", "counts", "sat"))
        self.setpoint_rad_s, self.measured_rad_s, self.duty, self.counts, self.saturated = sp, meas, duty, counts, sat
        self._integ, self._deriv, self._perr = v["integ"], v["deriv"], v["perr"]

    def _bind_views(self) -> None:
        c = self._c
        self.setpoint_rad_s, self.measured_rad_s, self.duty = c.sp, c.meas, c.duty
        self.counts, self.saturated, self._prev = c.counts, c.sat, c.prev
        self._integ, self._deriv, self._perr = c.integ, c.deriv, c.perr

    def _params_to_state(self) -> None:
        p = self._pid
        c, v = self._c, self._v
        if c is not None:
            # float32 values, held exactly in the struct's doubles (the C tick casts back)
            c.kp, c.ki, c.kd, c.dt = float(p.kp), float(p.ki), float(p.kd), float(p.dt_s)
            c.umin, c.umax, c.nfilt = p.u_min, p.u_max, p.derivative_filter_n
        if v is not None:
            for field, value in (("kp", p.kp), ("ki", p.ki), ("kd", p.kd), ("dt", p.dt_s), ("umin", p.u_min),
                                 ("umax", p.u_max), ("nfilt", p.derivative_filter_n)):
                v[field] = value

    @property
    def kernel_state(self) -> DsPicState | ctypes.Array | None:
        """The state the compiled plant ticks: one struct, or the array of N. None for a
        subclass with its own tick, which the C tick (this class's) would not be."""
        cls = type(self)
        if cls._tick_float is not DsPicFirmware._tick_float or cls._tick_array is not DsPicFirmware._tick_array:
            return None
        if self.n is not None:
            return self._cn
        if isinstance(self._c, _PyState):
            # the state moves into C memory once, when the plant binds its compiled loop:
            # right after the firmware is made, before anyone has taken a view of it
            self._c = self._c.to_struct()
            self._bind_views()
        return self._c

    @property
    def _last_command_us(self) -> int | None:
        c, v = self._c, self._v
        if c is not None:
            return c.last_cmd_us if c.has_cmd else None
        return int(v["last_cmd_us"][0]) if v["has_cmd"][0] else None

    @_last_command_us.setter
    def _last_command_us(self, us: int) -> None:
        c, v = self._c, self._v
        if c is not None:
            c.last_cmd_us, c.has_cmd = us, True
        else:
            v["last_cmd_us"], v["has_cmd"] = us, True

    def gains(self) -> dict[str, float]:
        c = self.config
        return {"kp": c.kp, "ki": c.ki, "kd": c.kd}

    def host_driver(self) -> LastCountsDriver:
        return LastCountsDriver(self)

    def set_gains(self, kp: float, ki: float, kd: float) -> None:
        """New PID gains from the host; the integrators carry over (bumpless enough at
        the paper's gains, where the integral term dominates)."""
        self.config = replace(self.config, kp=kp, ki=ki, kd=kd)
        self._pid = self.config.pid
        self._params_to_state()

    def command(self, w_left: Any, w_right: Any, *, now_s: float, arm: bool = True, enable: bool = True) -> None:
        """A valid setpoint from the host: feeds the watchdog. `arm` arms a disarmed
        robot (and clears a watchdog trip); without it a disarmed robot stays disarmed,
        which is the latch. `enable=False` stops and disarms."""
        c = self._c
        # the setpoints as the firmware holds them: float32 (fw_command's float arguments),
        # rounded through a float32 buffer (a quarter of what numpy's scalar costs)
        if c is not None and c.armed and arm and enable:
            # the host's every period in `twin sim`: an armed robot gets a new setpoint
            sp, f = self.setpoint_rad_s, self._f32
            f[0] = w_left
            f[1] = w_right
            sp[0] = f[0]
            sp[1] = f[1]
            c.last_cmd_us = round(now_s * 1e6)
            c.has_cmd = True
            return
        sp = self.setpoint_rad_s
        if self.n is None:
            f = self._f32
            f[0] = w_left
            f[1] = w_right
            sp[0] = f[0]
            sp[1] = f[1]
        else:
            sp[0][...] = np.asarray(w_left, dtype=np.float32)
            sp[1][...] = np.asarray(w_right, dtype=np.float32)
        self._last_command_us = round(now_s * 1e6)
        if not enable:
            self._disarm(True)
        elif not arm:
            pass
        elif self.n is None:
            if not self.armed:
                self.armed = True
                self.watchdog_tripped = False
                self._reset_pid(True)
        else:
            newly = ~self.armed
            if newly.any():
                self.armed = True
                self.watchdog_tripped = self.watchdog_tripped & ~newly
                self._reset_pid(newly)

    def _reset_pid(self, which: Any) -> None:
        if self.n is None:
            for v in (self._integ, self._deriv, self._perr):
                v[0] = v[1] = 0.0
        else:
            w = np.asarray(which)[..., None]
            for v in (self._integ, self._deriv, self._perr):
                v[...] = np.where(w, 0.0, v)

    @property
    def pid_states(self) -> list[PIDState]:
        """Each wheel's PID state (integral, filtered derivative, previous error), a copy."""
        if self.n is None:
            return [PIDState(self._integ[i], self._deriv[i], self._perr[i]) for i in (0, 1)]
        return [PIDState(self._integ[:, i].copy(), self._deriv[:, i].copy(), self._perr[:, i].copy())
                for i in (0, 1)]

    def _disarm(self, which: Any) -> None:
        # duty 0 is no saturation: the flags say what the duty is now (as the C core's do)
        if self.n is None:
            self.armed = False
            self.duty[0] = self.duty[1] = 0.0
            self.saturated[0] = self.saturated[1] = False
        else:
            which = np.asarray(which)
            self.armed = self.armed & ~which
            for d in self.duty:
                d[...] = np.where(which, 0.0, d)
            for f in self.saturated:
                f[...] = np.where(which, False, f)
        self._reset_pid(which)

    def _tick_float(self, counts_left: int, counts_right: int, *, now_s: float) -> tuple[float, float]:
        """One timer interrupt: sample encoders, run the PIDs, return the duties, on the
        state struct. twin/csrc/plant.c's tw_dspic_tick is this function in C (held to it
        bit for bit by tests/test_kernel.py), and runs where `twin sim` can."""
        c = self._c
        c.ticks += 1
        counts, meas, prev = self.counts, self.measured_rad_s, self._prev
        counts[0] = counts_left
        counts[1] = counts_right
        if c.has_prev:
            k = self._rad_per_count_tick
            meas[0] = float(F32(counts_left - prev[0]) * k)
            meas[1] = float(F32(counts_right - prev[1]) * k)
        else:
            c.has_prev = True
        prev[0] = counts_left
        prev[1] = counts_right
        if c.armed and (not c.has_cmd or round(now_s * 1e6) - c.last_cmd_us > self._watchdog_us):
            c.tripped = True
            self._disarm(True)
        if not c.armed:
            return 0.0, 0.0
        p, sp, ig, dv, pe = self._pid, self.setpoint_rad_s, self._integ, self._deriv, self._perr
        duty, sat = self.duty, self.saturated
        for i in (0, 1):  # in float32, as the C firmware: the state holds float32 values
            u, new = pid_step(F32(sp[i]) - F32(meas[i]), PIDState(F32(ig[i]), F32(dv[i]), F32(pe[i])), p)
            ig[i], dv[i], pe[i] = float(new.integral), float(new.derivative), float(new.prev_error)
            duty[i] = u = float(u)
            sat[i] = u >= p.u_max or u <= p.u_min
        return duty[0], duty[1]

    def _tick_array(self, counts_left: np.ndarray, counts_right: np.ndarray, *,
                    now_s: float) -> tuple[np.ndarray, np.ndarray]:
        """`_tick_float` for N robots, by the same expressions over numpy columns of the
        state: the robots that are not armed keep their PID state and get duty 0, as the
        single firmware returns early for them."""
        v = self._v
        v["ticks"] += 1
        counts, meas, prev = self.counts, self.measured_rad_s, v["prev"]
        counts[0][...] = counts_left
        counts[1][...] = counts_right
        if v["has_prev"][0]:
            k = self._rad_per_count_tick
            meas[0][...] = (counts_left - prev[:, 0]).astype(np.float32) * k
            meas[1][...] = (counts_right - prev[:, 1]).astype(np.float32) * k
        else:
            v["has_prev"] = True
        prev[:, 0] = counts_left
        prev[:, 1] = counts_right
        last = self._last_command_us
        if last is None or round(now_s * 1e6) - last > self._watchdog_us:
            trip = self.armed
            if trip.any():
                self.watchdog_tripped = self.watchdog_tripped | trip
                self._disarm(trip)
        armed = self.armed
        if not armed.any():
            return self.duty[0].copy(), self.duty[1].copy()
        p, sp = self._pid, self.setpoint_rad_s
        ig, dv, pe = self._integ, self._deriv, self._perr
        every = armed.all()  # the usual case: no robot to hold back, no masking
        f32 = np.float32
        for i in (0, 1):  # float32 columns: every operation rounded as the C firmware's
            u, new = pid_step(sp[i].astype(f32) - meas[i].astype(f32),
                              PIDState(ig[:, i].astype(f32), dv[:, i].astype(f32), pe[:, i].astype(f32)), p)
            sat = (u >= p.u_max) | (u <= p.u_min)
            if every:
                ig[:, i], dv[:, i], pe[:, i] = new
                self.duty[i][...] = u
                self.saturated[i][...] = sat
            else:
                for col, value in zip((ig, dv, pe), new, strict=True):
                    col[:, i] = np.where(armed, value, col[:, i])
                self.duty[i][...] = np.where(armed, u, 0.0)
                self.saturated[i][...] = np.where(armed, sat, self.saturated[i])
        return self.duty[0].copy(), self.duty[1].copy()

    @property
    def last_command_s(self) -> float | None:
        """When the last valid setpoint arrived (s), or None: what the watchdog counts from
        (in whole microseconds, as `round(now_s * 1e6)`)."""
        return None if self._last_command_us is None else self._last_command_us * 1e-6
