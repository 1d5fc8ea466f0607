"""Fitting the twin's MJCF to a recorded robot session with `mujoco.sysid`.

    rec = Recording("bench-01", time_s, duty, counts, encoder_cpr=6400, supply_voltage_v=12)
    cal = calibrate([rec])                          # the scene's robot fitted to it
    print(cal.summary())                            # values, 95 % intervals, what was fixed
    write_calibrated(cal, "calibrated.xml")         # a scene and its robot, ready for --set model=
    check = closed_loop_check("calibrated.xml", rec)  # the fitted twin under the recorded setpoints

What is fitted. The model `calibrate` simulates is the whole robot on the floor from the
MJCF scene, driven open-loop by the recorded voltages (duty times supply, held over each
firmware tick), and compared with the recorded encoder angles at every tick. The whole
robot rather than each wheel alone: on the floor each wheel carries part of the chassis'
inertia (about a tenth of the total), and a wheel-alone model (chassis held in the air)
fitted to floor data cannot match it (measured: 27 counts RMS left, R 25-34 % off, where
the floor model leaves the encoder's 0.3). Open-loop rather than through the firmware:
the recorded duty is what the motors saw, so the fit needs no PID and its cost is
smooth; the firmware's PID with integer counts gives a jagged cost a gradient method
stalls on. `closed_loop_check` then runs the fitted model through the firmware under the
recorded setpoints.

What the data can say. A first-order DC motor without inductance, loaded by an inertia,
shows two numbers: its volts-to-acceleration gain K/(R J) and its speed decay
(K^2/R + b)/J; the robot's two modes (straight and spinning) load it with different
inertias, which adds their ratio. K^2/R and the gearbox damping b act alike, and scaling
R down and every inertia, mass and damping up together changes almost nothing (only the
wheels' and caster's own masses resist). So `calibrate` looks at the Jacobian at the
nominal values and frees the candidates in the order given as long as each adds a
direction the data can see (a 10 % change moves the counts by more than
`min_sensitivity_counts` RMS, and no more than `max_collinearity` of its effect is that
of those already free); the rest stay at the MJCF's values and `Calibration.fixed` says
why. On an `excitation` session that frees resistance, motor constant and armature, and
fixes damping (about 6 % of the speed losses, the rest being back-EMF), caster friction
(too small to see), chassis mass (it trades against the armature) and tire friction (no
gradient while the tires grip). Identifiable means identifiable given the fixed values:
`Calibration.leverage` says how far each fitted value moves per % a fixed one is off
(the chassis mass sets the scale: R moves -0.9 % and the armature +0.95 % per % of
mass, K 0.05 %), so weigh the robot. Intervals are sysid's `calculate_intervals`,
widened for the residuals' autocorrelation (quantisation is not white noise).

Timing convention of a recording: `counts[i]` are sampled at `time_s[i]`, and `duty[i]` is
the duty the firmware computed from them and applied from `time_s[i]` to `time_s[i+1]`:
one row per firmware tick, as the firmware's timer interrupt sees it.

Nothing here is thread-safe across calls that share a `Calibration`; `calibrate` itself
uses `n_threads` MuJoCo rollouts in parallel. Requires the `mujoco[sysid]` extra.
"""

from __future__ import annotations

import difflib
import io
import logging
import math
import re
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import mujoco
import mujoco.rollout
import numpy as np

from .config import divides
from .errors import ModelError, TwinError
from .firmwares import model_config
from .firmwares.dspic import DsPicFirmware
from .model import load_robot, locate
from .outputs import atomic_write
from .plant import Plant

_SYSID_HINT = "calibration needs MuJoCo's sysid toolbox: pip install 'mujoco[sysid]' (or this project's sysid extra)"


class CalibrationError(TwinError):
    """A recording, a parameter name or a fit the calibration cannot use."""


def _sysid():
    """mujoco.sysid, or a CalibrationError saying what to install: without its extra's
    dependencies the module imports silently as an empty namespace."""
    try:
        from mujoco import sysid
    except ImportError:
        raise CalibrationError(_SYSID_HINT) from None
    if not hasattr(sysid, "optimize"):
        raise CalibrationError(_SYSID_HINT)
    return sysid


# -- the candidates -------------------------------------------------------------------


@dataclass(frozen=True)
class _Candidate:
    name: str
    unit: str
    read: Callable[[mujoco.MjSpec], float]
    write: Callable[[mujoco.MjSpec, float], None]
    note: str  # the physics behind it being fixed, said beside the evidence


def _motors(spec: mujoco.MjSpec):
    return (spec.actuator("left_motor"), spec.actuator("right_motor"))


def _wheel_joints(spec: mujoco.MjSpec):
    return (spec.joint("left_wheel"), spec.joint("right_wheel"))


def _set_gain(index: int):
    def write(spec: mujoco.MjSpec, v: float) -> None:
        # dcmotor compiles R and K into gainprm[0:2]; the parsed spec already holds them
        # there (from nominal= or explicit attributes), and compile keeps what we write
        for a in _motors(spec):
            a.gainprm[index] = v
    return write


def _set_damping(spec: mujoco.MjSpec, v: float) -> None:
    for j in _wheel_joints(spec):
        j.damping[0] = v


def _set_armature(spec: mujoco.MjSpec, v: float) -> None:
    for a in _motors(spec):
        a.armature = v


def _set_mass(spec: mujoco.MjSpec, v: float) -> None:
    # the chassis's <inertial>: the same solids heavier, so the inertia scales with the mass
    b = spec.body("chassis")
    b.inertia = np.asarray(b.inertia) * (v / b.mass)
    b.mass = v


def _set_tire(spec: mujoco.MjSpec, v: float) -> None:
    for g in (spec.geom("left_wheel"), spec.geom("right_wheel")):
        g.friction[0] = v


def _set_caster(spec: mujoco.MjSpec, v: float) -> None:
    spec.geom("caster").friction[0] = v


CANDIDATES: dict[str, _Candidate] = {c.name: c for c in (
    _Candidate("motor_resistance_ohm", "ohm", lambda s: float(_motors(s)[0].gainprm[0]), _set_gain(0),
               "the motor shows R only through K/R and K^2/R"),
    _Candidate("motor_constant_nm_a", "N m/A", lambda s: float(_motors(s)[0].gainprm[1]), _set_gain(1),
               "the motor shows K only through K/R and K^2/R"),
    _Candidate("rotor_armature_kgm2", "kg m^2", lambda s: float(_motors(s)[0].armature), _set_armature,
               "inertia shows only in accelerations"),
    _Candidate("joint_damping_nms_rad", "N m s/rad", lambda s: float(_wheel_joints(s)[0].damping[0]), _set_damping,
               "acts like the back-EMF damping K^2/R, of which it is ~6 %"),
    _Candidate("caster_friction", "-", lambda s: float(s.geom("caster").friction[0]), _set_caster,
               "the caster's drag is small beside the motors' losses"),
    _Candidate("chassis_mass_kg", "kg", lambda s: float(s.body("chassis").mass), _set_mass,
               "from wheel motion it trades against the armature: weigh the robot"),
    _Candidate("wheel_friction", "-", lambda s: float(s.geom("left_wheel").friction[0]), _set_tire,
               "acts only when a tire slips"),
)}

#: what an excitation session always shows: fixed, they are worth a warning
_MOTOR_TERMS = ("motor_resistance_ohm", "motor_constant_nm_a", "rotor_armature_kgm2")

#: the order in which candidates are freed. The motor's own numbers first: they vary most
#: between units and with temperature. Damping after them, so it is the one fixed of the
#: four a first-order motor cannot all show: it is ~6 % of the speed-proportional torque
#: (the rest is back-EMF), so 30 % wrong moves the others ~2 %, where a fixed K 30 % off
#: leaves no positive damping that fits (measured: the fit runs into its bounds). Mass
#: last: a scale measures it.
DEFAULT_PARAMS: tuple[str, ...] = tuple(CANDIDATES)


def check_param_names(names: Sequence[str]) -> tuple[str, ...]:
    """The names, checked against CANDIDATES. Raises CalibrationError with a 'did you mean'."""
    out = []
    for name in names:
        if name not in CANDIDATES:
            close = difflib.get_close_matches(name, CANDIDATES, n=1, cutoff=0.5)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise CalibrationError(f"unknown calibration parameter '{name}'{hint}; known: {', '.join(CANDIDATES)}")
        if name not in out:
            out.append(name)
    if not out:
        raise CalibrationError("no calibration parameters given; known: " + ", ".join(CANDIDATES))
    return tuple(out)


# -- the recording --------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Recording:
    """One session, one row per firmware tick (see the module's timing convention).

    time_s (n,) s, evenly spaced at the firmware period; duty (n, 2) in [-1, 1], left
    then right; counts (n, 2) integer encoder counts, unwrapped (the telemetry's i32
    counters wrap; this takes them continuous); setpoint_rad_s (n, 2), optional,
    the wheel-speed setpoints in force at each tick (needed only by closed_loop_check)."""

    name: str
    time_s: np.ndarray
    duty: np.ndarray
    counts: np.ndarray
    encoder_cpr: int
    supply_voltage_v: float
    setpoint_rad_s: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.time_s, dtype=float)
        n = t.shape[0] if t.ndim == 1 else -1
        if n < 3:
            raise CalibrationError(f"recording '{self.name}': time_s must be 1-D with at least 3 ticks, "
                                   f"got shape {t.shape}")
        for label in ("duty", "counts") + (("setpoint_rad_s",) if self.setpoint_rad_s is not None else ()):
            a = np.asarray(getattr(self, label))
            if a.shape != (n, 2):
                raise CalibrationError(f"recording '{self.name}': {label} must have shape ({n}, 2), got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise CalibrationError(f"recording '{self.name}': {label} has non-finite values")
        dt = np.diff(t)
        period = float(np.median(dt))
        if not period > 0 or np.max(np.abs(dt - period)) > 1e-3 * period:
            raise CalibrationError(f"recording '{self.name}': time_s must rise evenly by the firmware period, "
                                   f"got steps from {dt.min():.6g} to {dt.max():.6g} s (ticks missing?)")
        if np.max(np.abs(self.duty)) > 1.0 + 1e-9:
            raise CalibrationError(f"recording '{self.name}': duty must lie in [-1, 1], got up to "
                                   f"{np.max(np.abs(self.duty)):.3g}")
        if self.encoder_cpr <= 0 or not self.supply_voltage_v > 0:
            raise CalibrationError(f"recording '{self.name}': encoder_cpr and supply_voltage_v must be > 0, got "
                                   f"{self.encoder_cpr} and {self.supply_voltage_v}")
        object.__setattr__(self, "time_s", t - t[0])
        object.__setattr__(self, "duty", np.asarray(self.duty, dtype=float))
        object.__setattr__(self, "counts", np.asarray(self.counts, dtype=np.int64))

    @classmethod
    def from_telemetry(cls, name: str, robot_time_us, counts_left, counts_right, duty_left, duty_right, *,
                       encoder_cpr: int, supply_voltage_v: float, setpoint_rad_s=None) -> Recording:
        """A recording from TELEMETRY fields as the protocol carries them, one frame per
        firmware tick: the robot's clock in us, its wrapping i32 counters, its duties."""
        t = np.asarray(robot_time_us, dtype=np.int64)
        if t.ndim != 1 or t.size < 3:
            raise CalibrationError(f"recording '{name}': need at least 3 telemetry frames, got {t.size}")
        # the robot's u32 microsecond clock wraps after 71 minutes: unwrap as the counters
        t = np.concatenate([[0], np.cumsum(np.diff(t) % (1 << 32))])
        counts = []
        for c in (counts_left, counts_right):
            c = np.asarray(c, dtype=np.int64)
            step = (np.diff(c) + (1 << 31)) % (1 << 32) - (1 << 31)
            counts.append(np.concatenate([[c[0]], c[0] + np.cumsum(step)]))
        return cls(name, t * 1e-6, np.column_stack([duty_left, duty_right]), np.column_stack(counts),
                   encoder_cpr, supply_voltage_v, setpoint_rad_s=setpoint_rad_s)

    @property
    def period_s(self) -> float:
        return float(self.time_s[1] - self.time_s[0])

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1])

    def angles_rad(self) -> np.ndarray:
        """(n, 2) wheel angles; + 0.5 count centres the encoder's floor quantisation."""
        return (self.counts + 0.5) * (2.0 * math.pi / self.encoder_cpr)


#: a session whose wheels turn less than this, or whose duty stays below the next, has
#: nothing to fit: one revolution and a tenth of the supply are the least that moves a
#: gearmotor through its speed range at all
MIN_TRAVEL_REV = 1.0
MIN_DUTY = 0.1


def _check_excitation(rec: Recording) -> None:
    if np.any(rec.counts[1] != rec.counts[0]):
        # the fit starts each recording from the home keyframe, wheels still: a session
        # that starts in motion would be fitted from the wrong state
        raise CalibrationError(f"session '{rec.name}' starts with the wheels turning; calibrate from rest")
    # total travel, both ways: a back-and-forth session excites however little it nets
    travel = float(np.max(np.sum(np.abs(np.diff(rec.counts, axis=0)), axis=0))) / rec.encoder_cpr
    duty = float(np.max(np.abs(rec.duty)))
    if travel < MIN_TRAVEL_REV or duty < MIN_DUTY:
        raise CalibrationError(
            f"session '{rec.name}' excites too little to calibrate: the wheels turned {travel:.2f} rev "
            f"(need {MIN_TRAVEL_REV:g}) under at most {duty:.2f} duty (need {MIN_DUTY:g}); record one with "
            "`twin hil --excite`")


# -- the fit --------------------------------------------------------------------------


@dataclass(frozen=True)
class Calibration:
    """The result of `calibrate`: every candidate asked for, free or fixed.

    values, nominal: name -> value in the name's unit; interval: name -> 95 % half-width
    (free ones; 0 for fixed ones, which are not estimated); fixed: name -> why;
    correlation: (k, k) over `free`, in that order; rms_counts_before/after: the fit's
    residual, RMS encoder counts over both wheels and every tick."""

    model_path: Path
    sessions: tuple[str, ...]
    date: str
    free: tuple[str, ...]
    fixed: dict[str, str]
    values: dict[str, float]
    nominal: dict[str, float]
    interval: dict[str, float]
    correlation: np.ndarray
    rms_counts_before: float
    rms_counts_after: float
    iterations: int
    wall_time_s: float
    #: free -> fixed -> how many % the fitted value moves per % the fixed one is off
    #: (from the Jacobian at the nominal): what "identifiable" is conditional on
    leverage: dict[str, dict[str, float]] = field(default_factory=dict)
    warnings: tuple[str, ...] = field(default=())

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: what `--json` prints."""
        return {
            "model": str(self.model_path), "sessions": list(self.sessions), "date": self.date,
            "parameters": {
                n: {"value": self.values[n], "nominal": self.nominal[n], "unit": CANDIDATES[n].unit,
                    "interval_95": self.interval[n] if n in self.free else None,
                    "fixed": self.fixed.get(n)}
                for n in self.values
            },
            "correlation": {"names": list(self.free), "matrix": self.correlation.round(6).tolist()},
            "rms_counts_before": self.rms_counts_before, "rms_counts_after": self.rms_counts_after,
            "leverage": self.leverage,
            "iterations": self.iterations, "wall_time_s": self.wall_time_s, "warnings": list(self.warnings),
        }

    def summary(self) -> str:
        lines = [f"calibrated {self.model_path.name} on {', '.join(self.sessions)} ({self.date})"]
        for n in self.values:
            unit = CANDIDATES[n].unit
            if n in self.free:
                rel = self.interval[n] / abs(self.values[n]) * 100 if self.values[n] else math.inf
                lines.append(f"  {n:24s} {self.values[n]:.5g} +/- {self.interval[n]:.2g} {unit} (95 %, {rel:.2g} %);"
                             f" nominal {self.nominal[n]:.5g}")
            else:
                lines.append(f"  {n:24s} {self.values[n]:.5g} {unit} fixed: {self.fixed[n]}")
        for n, lev in self.leverage.items():
            big = sorted(lev.items(), key=lambda kv: -abs(kv[1]))[:2]
            if big and abs(big[0][1]) >= 0.05:
                lines.append(f"  {n} moves " + ", ".join(f"{v:+.2g} % per % of {k}" for k, v in big)
                             + " if those fixed values are off")
        lines.append(f"  residual: {self.rms_counts_before:.4g} -> {self.rms_counts_after:.4g} counts RMS"
                     f" ({self.iterations} iterations, {self.wall_time_s:.1f} s)")
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def _initial_state(model: mujoco.MjModel, rec: Recording) -> np.ndarray:
    data = mujoco.MjData(model)
    key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")
    mujoco.mj_resetDataKeyframe(model, data, max(key, 0))
    a0 = rec.angles_rad()[0]
    for side, angle in zip(("left_wheel", "right_wheel"), a0, strict=True):
        data.qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, side)]] = angle
    mujoco.mj_forward(model, data)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return state


class _Problem:
    """The recordings as sysid sees them: one ModelSequences per recording, the controls
    held over each tick at the physics step, and a residual in encoder counts."""

    def __init__(self, sysid, spec: mujoco.MjSpec, recordings: Sequence[Recording]) -> None:
        self.sysid = sysid
        model = spec.compile()
        dt = float(model.opt.timestep)
        self.wheel_qpos = np.array([model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)]
                                    for j in ("left_wheel", "right_wheel")])
        self.recordings = list(recordings)
        self.n_phys = []
        self.sequences = []
        for rec in recordings:
            n_phys = divides(rec.period_s, dt)
            if n_phys is None:
                raise CalibrationError(f"recording '{rec.name}': its tick ({rec.period_s * 1e3:g} ms) must be a whole "
                                       f"number of the model's {dt * 1e3:g} ms physics steps")
            self.n_phys.append(n_phys)
            n = len(rec.time_s)
            # (n - 1) ticks of n_phys steps, plus the row sysid drops as the last control
            volts = np.repeat(rec.duty[:-1] * rec.supply_voltage_v, n_phys, axis=0)
            volts = np.vstack([volts, volts[-1:]])
            ctrl = sysid.TimeSeries(np.arange(volts.shape[0]) * dt, volts)
            # the encoders are the model's two jointpos sensors; the rest are not measured
            sens = np.full((n, model.nsensordata), np.nan)
            for i, s in enumerate(("left_wheel_angle", "right_wheel_angle")):
                sens[:, model.sensor_adr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, s)]] = \
                    rec.angles_rad()[:, i]
            meas = sysid.TimeSeries.from_names(rec.time_s, sens, model)
            self.sequences.append(sysid.ModelSequences(rec.name, spec, rec.name, _initial_state(model, rec), ctrl,
                                                       meas))
        self._sensor_cols = [model.sensor_adr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, s)]
                             for s in ("left_wheel_angle", "right_wheel_angle")]

    def modify_residual(self, rec: Recording, n_phys: int):
        """The residual of one recording: encoder counts, measured minus predicted, at
        every tick after the first. From the rollout's state, not its sensors: MuJoCo
        computes sensors before it integrates, a physics step behind the state."""
        sysid = self.sysid
        cols, qadr = self._sensor_cols, 1 + self.wheel_qpos  # state column 0 is time
        counts_per_rad = rec.encoder_cpr / (2.0 * math.pi)
        mapping = {"left_wheel_angle": (sysid.SignalType.MjSensor, np.array([0])),
                   "right_wheel_angle": (sysid.SignalType.MjSensor, np.array([1]))}

        def fn(params, pred_sensordata, measured_sensordata, model, return_pred_all, state=None, **_):
            # state row k is after step k + 1; tick j (j >= 1) ends step j * n_phys
            rows = np.arange(1, len(rec.time_s)) * n_phys - 1
            pred = state[rows][:, qadr]
            meas = measured_sensordata.data[1:, cols]
            res = (meas - pred) * counts_per_rad
            # the wheels' phase within their first count is unknown (+/- 0.5 count): a
            # constant per wheel, profiled out rather than fitted
            res = res - res.mean(axis=0)
            times = measured_sensordata.times[1:]
            return res, sysid.TimeSeries(times, pred, mapping), sysid.TimeSeries(times, meas, mapping)
        return fn


#: the box every fitted value stays in, as multiples of its nominal: a quarter to four
#: times covers any unit of a motor class and tells a fit that runs off from one that fits
_BOUNDS = (0.25, 4.0)


def _params(sysid, nominal: dict[str, float], names: Sequence[str], free: Sequence[str]):
    """A ParameterDict of multipliers on the nominal values: well scaled whatever the
    units (armature 1e-6, resistance 4), and the intervals come out relative."""
    pd = sysid.ParameterDict()
    for n in names:
        c = CANDIDATES[n]

        def modifier(s, p, _c=c, _nom=nominal[n]):
            _c.write(s, float(p.value[0]) * _nom)
        pd.add(sysid.Parameter(n, 1.0, *_BOUNDS, frozen=n not in free, modifier=modifier))
    return pd


def _build_model(params, spec: mujoco.MjSpec) -> mujoco.MjModel:
    # every parameter, frozen ones too: the spec is shared between builds, and a frozen
    # one must be back at its nominal after a Jacobian perturbed it
    for p in params.values():
        p.apply_modifier(spec)
    return spec.compile()


def _residual_fn(sysid, problem: _Problem, n_threads: int):
    # one residual closure per recording: each has its own tick length and scale
    fns = []
    for seq, rec, n_phys in zip(problem.sequences, problem.recordings, problem.n_phys, strict=True):
        fns.append(sysid.build_residual_fn(models_sequences=[seq], modify_residual=problem.modify_residual(rec, n_phys),
                                           build_model=_build_model, n_threads=n_threads, resample_true=False))

    def residual_fn(x, params, **kw):
        out = ([], [], [])
        for f in fns:
            r, p, m = f(x, params, **kw)
            for acc, v in zip(out, (r, p, m), strict=True):
                acc.extend(v)
        return out
    return residual_fn


def _flat(residual_fn, params) -> Callable[[np.ndarray], np.ndarray]:
    def f(x):
        return np.concatenate(residual_fn(x, params)[0])
    return f


def _jacobian(f, x: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Forward differences, all columns in one batched call (sysid rolls them out in
    parallel): (r0 (m,), J (m, k))."""
    cols = x[:, None] + step * np.eye(len(x))
    both = f(np.hstack([x[:, None], cols]))
    r0 = both[:, 0]
    return r0, (both[:, 1:] - r0[:, None]) / step


def _select(jac: np.ndarray, names: Sequence[str], *, min_sensitivity_counts: float,
            max_collinearity: float) -> tuple[list[str], dict[str, str]]:
    """Free names in order while each adds a direction the data sees.

    A column is a parameter's effect on every tick's count per unit of its multiplier.
    It is kept if a 10 % change moves the counts by more than `min_sensitivity_counts`
    RMS, and if the part of it the already-free columns cannot explain is more than
    1 - `max_collinearity` of it (a squared multiple correlation below max_collinearity)."""
    m = jac.shape[0]
    free, fixed, basis = [], {}, np.zeros((m, 0))
    for i, n in enumerate(names):
        col = jac[:, i]
        rms10 = 0.1 * float(np.linalg.norm(col)) / math.sqrt(m)
        if rms10 < min_sensitivity_counts:
            fixed[n] = (f"too small to see: a 10 % change moves the counts by {rms10:.2g} RMS "
                        f"({CANDIDATES[n].note})")
            continue
        if basis.shape[1]:
            coef, *_ = np.linalg.lstsq(basis, col, rcond=None)
            explained = 1.0 - float(np.sum((col - basis @ coef) ** 2) / np.sum(col ** 2))
        else:
            explained = 0.0
        if explained > max_collinearity:
            partners = [free[k] for k in np.argsort(-np.abs(coef))[:2]]
            fixed[n] = (f"not separable: all but {1.0 - explained:.1g} of its effect is that of "
                        f"{' and '.join(partners)} ({CANDIDATES[n].note})")
            continue
        free.append(n)
        basis = np.hstack([basis, col[:, None]])
    return free, fixed


def _autocorrelation_factor(residuals: Sequence[np.ndarray], max_lag: int = 400) -> float:
    """How much wider the intervals must be than iid residuals would make them.

    The encoder's quantisation error is no white noise: while a wheel turns slowly it
    stays put for many ticks. For each channel, 1 + 2 sum(rho_k) over the lags until the
    autocorrelation first turns negative (Geyer's initial positive sequence) is the
    ratio of the variance of a mean to its iid value; the square root of the largest
    widens every interval."""
    worst = 1.0
    for r in residuals:
        for c in np.atleast_2d(r.T):
            c = c - c.mean()
            v = float(c @ c)
            if v == 0.0:
                continue
            total = 1.0
            for k in range(1, min(max_lag, c.size - 1)):
                rho = float(c[:-k] @ c[k:]) / v
                if rho <= 0.0:
                    break
                total += 2.0 * rho
            worst = max(worst, total)
    return math.sqrt(worst)


def calibrate(recordings: Recording | Sequence[Recording], *, model: str | Path = "scene",
              params: Sequence[str] = DEFAULT_PARAMS, fix_unidentifiable: bool = True,
              min_sensitivity_counts: float = 0.5, max_collinearity: float = 0.999,
              max_iters: int = 50, xtol: float = 1e-5, n_threads: int | None = None) -> Calibration:
    """Fit the candidates `params` of the MJCF scene `model` to the recordings.

    With `fix_unidentifiable` (the default) candidates the data cannot separate are fixed
    at the model's values and named in `Calibration.fixed` with the reason; without it
    every name is fitted and the intervals and correlations say how well. Raises
    CalibrationError (a session that excites too little, an unknown name, a fit that
    leaves nothing to free) and ModelError."""
    wall0 = time.perf_counter()
    sysid = _sysid()
    recs = [recordings] if isinstance(recordings, Recording) else list(recordings)
    if not recs:
        raise CalibrationError("no recordings to calibrate on")
    names = check_param_names(params)
    for rec in recs:
        _check_excitation(rec)
    robot = load_robot(model)  # the twin's own checks: names, dcmotor actuators, numerics
    for rec in recs:
        if rec.encoder_cpr != robot.encoder_cpr:
            raise CalibrationError(f"recording '{rec.name}' has {rec.encoder_cpr} counts per revolution, the "
                                   f"model {robot.path.name} {robot.encoder_cpr}")
    spec = mujoco.MjSpec.from_file(str(robot.path))
    nominal = {n: CANDIDATES[n].read(spec) for n in names}
    n_threads = n_threads or min(8, len(names) + 1)
    # sysid logs through absl at INFO and WARNING; the caller gets a Calibration instead
    absl_log = logging.getLogger("absl")
    level = absl_log.level
    absl_log.setLevel(logging.ERROR)
    try:
        problem = _Problem(sysid, spec, recs)
        residual_fn = _residual_fn(sysid, problem, n_threads)
        pd_all = _params(sysid, nominal, names, names)
        f_all = _flat(residual_fn, pd_all)
        x0 = np.ones(len(names))
        r0, jac0 = _jacobian(f_all, x0, 1e-4)
        rms_before = float(np.sqrt(np.mean(r0 ** 2)))
        if fix_unidentifiable:
            free, fixed = _select(jac0, names, min_sensitivity_counts=min_sensitivity_counts,
                                  max_collinearity=max_collinearity)
        else:
            free, fixed = list(names), {}
        if not free:
            raise CalibrationError(f"sessions {', '.join(r.name for r in recs)} leave no parameter to fit: "
                                   + "; ".join(f"{n} {why}" for n, why in fixed.items()))
        pd = _params(sysid, nominal, names, free)
        # the backend prints every iteration whatever optimize's verbose says: to a buffer.
        # mu_factor 10, not 1.26: at the noise floor no step reduces the cost, and the
        # backend raises mu to mu_max before it stops, one 30 s rollout per rise (measured:
        # 140 rollouts, 30 s, at 1.26; 14 at 10)
        opt, res = sysid.optimize(pd, residual_fn, optimizer="mujoco", verbose=False, max_iters=max_iters,
                                  eps=1e-6, xtol=xtol, mu_factor=10.0, output=io.StringIO())
        f = _flat(residual_fn, opt)
        x = opt.as_vector()
        r, jac = _jacobian(f, x, 1e-4)
        cov, half = sysid.calculate_intervals([r], jac)
        n_ticks = [len(rec.time_s) - 1 for rec in recs]
        chunks = np.split(r, np.cumsum([2 * n for n in n_ticks])[:-1])
        widen = _autocorrelation_factor([c.reshape(-1, 2) for c in chunks])
        cov, half = cov * widen ** 2, half * widen
    finally:
        absl_log.setLevel(level)
    iters = len(res.extras.get("objective", ())) or max_iters
    sd = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
    corr = cov / np.outer(sd, sd)
    values = dict(nominal)
    interval = dict.fromkeys(names, 0.0)
    for i, n in enumerate(free):
        values[n] = float(x[i] * nominal[n])
        interval[n] = float(half[i] * nominal[n])
    # d x_free / d x_fixed at fixed residual: -(Jf' Jf)^-1 Jf' Jx, both in multipliers
    idx = {n: i for i, n in enumerate(names)}
    jf = jac0[:, [idx[n] for n in free]]
    leverage: dict[str, dict[str, float]] = {n: {} for n in free}
    for n in fixed:
        moved = -np.linalg.lstsq(jf, jac0[:, idx[n]], rcond=None)[0]
        for i, m in enumerate(free):
            leverage[m][n] = round(float(moved[i]), 4)
    warnings = [f"the sessions excite too little to fit {n}; it keeps the model's {nominal[n]:.5g} {CANDIDATES[n].unit}"
                for n in _MOTOR_TERMS if n in fixed]
    lo, hi = _BOUNDS
    for i, n in enumerate(free):
        if abs(x[i] - lo) < 1e-3 or abs(x[i] - hi) < 1e-3:
            warnings.append(f"{n} stopped at its bound ({x[i]:g} x nominal): the model cannot match the session")
        if not math.isfinite(interval[n]) or interval[n] > 0.05 * abs(values[n]):
            warnings.append(f"{n} is poorly determined: +/- {interval[n] / abs(values[n]) * 100:.3g} % (95 %)")
    return Calibration(
        model_path=robot.path, sessions=tuple(r.name for r in recs),
        date=datetime.now(UTC).strftime("%Y-%m-%d"), free=tuple(free), fixed=fixed, values=values,
        nominal=nominal, interval=interval, correlation=corr, rms_counts_before=rms_before,
        rms_counts_after=float(np.sqrt(np.mean(r ** 2))), iterations=iters,
        wall_time_s=time.perf_counter() - wall0, leverage=leverage, warnings=tuple(warnings))


# -- writing the calibrated MJCF ------------------------------------------------------

# where each candidate lives in an MJCF of diffbot.xml's structure, and which attribute
_WHERE = {
    "joint_damping_nms_rad": (".//default[@class='wheel']/joint", "damping"),
    "rotor_armature_kgm2": (".//default[@class='wheel']/dcmotor", "armature"),
    "chassis_mass_kg": (".//body[@name='chassis']/inertial", "mass"),
    "wheel_friction": (".//default[@class='tire']/geom", "friction"),
    "caster_friction": (".//default[@class='caster']/geom", "friction"),
}
_MOTOR = ".//default[@class='wheel']/dcmotor"


def _robot_file(scene: Path) -> tuple[Path, str | None]:
    """The file holding the robot, and the include text naming it (None: the scene is one file)."""
    text = scene.read_text()
    m = re.search(r'<include\s+file="([^"]+)"\s*/>', text)
    return (scene.parent / m.group(1), m.group(0)) if m else (scene, None)


def _comment(parent: ET.Element, child: ET.Element, text: str) -> None:
    i = list(parent).index(child)
    c = ET.Comment(f" {text} ")
    before = parent[i - 1].tail if i > 0 else parent.text
    c.tail = before if before and before.strip() == "" else "\n"
    parent.insert(i, c)


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def write_model(values: dict[str, float], out: str | Path, *, model: str | Path = "scene",
                notes: dict[str, str] | None = None, header: str = "") -> list[Path]:
    """Write `model` with `values` (CANDIDATES names) in place: `out` a scene, and beside
    it the robot it includes (`<out stem>_<robot file name>`).

    The robot file is the source robot's MJCF, structure and comments kept, each value
    replaced and preceded by its `notes` entry as a comment; `out` is the source scene
    with its include pointing at it, so `--set model=out` and `load_robot(out)` use the
    new robot. A scene that is one file is written whole to `out`. Returns the paths."""
    names = check_param_names(list(values)) if values else ()
    notes = notes or {}
    scene = locate(model)
    out = Path(out)
    robot_src, include = _robot_file(scene)
    robot_out = out if include is None else out.with_name(f"{out.stem}_{robot_src.name}")
    text = robot_src.read_text()
    head = text[: text.index("<mujoco")]
    root = ET.fromstring(text, parser=ET.XMLParser(target=ET.TreeBuilder(insert_comments=True)))
    parents = {c: p for p in root.iter() for c in p}

    def find(path: str) -> ET.Element:
        el = root.find(path)
        if el is None:
            raise ModelError(f"cannot write the calibration: {robot_src} has no element at {path}")
        return el

    for n in names:
        if n in ("motor_resistance_ohm", "motor_constant_nm_a"):
            continue
        path, attr = _WHERE[n]
        el = find(path)
        if attr == "friction":
            rest = (el.get("friction") or "1").split()[1:]
            el.set("friction", " ".join([_fmt(values[n]), *rest]))
        elif n == "chassis_mass_kg":
            # the same solids heavier: the principal inertia scales with the mass
            scale = values[n] / float(el.get("mass"))
            el.set("diaginertia", " ".join(f"{float(x) * scale:.10g}" for x in el.get("diaginertia").split()))
            el.set(attr, _fmt(values[n]))
        else:
            el.set(attr, _fmt(values[n]))
        if n in notes:
            _comment(parents[el], el, notes[n])
    motor = [n for n in ("motor_resistance_ohm", "motor_constant_nm_a") if n in names]
    if motor:
        el = find(_MOTOR)
        # R and K explicit: nominal= would derive both again from the datasheet point,
        # so the one not given keeps the value the source compiles to
        source = mujoco.MjSpec.from_file(str(scene)).actuator("left_motor").gainprm
        nominal = el.attrib.pop("nominal", None)
        el.set("resistance", _fmt(values.get("motor_resistance_ohm", float(source[0]))))
        el.set("motorconst", _fmt(values.get("motor_constant_nm_a", float(source[1]))))
        if nominal:
            _comment(parents[el], el, f'replaces nominal="{nominal}": R and K as it derives them, then as given')
        for n in motor:
            if n in notes:
                _comment(parents[el], el, notes[n])
    robot_text = (f"<!--\n{header}\n-->\n" if header else "") + head + ET.tostring(root, encoding="unicode") + "\n"
    atomic_write(robot_out, lambda f: f.write(robot_text))
    written = [robot_out]
    if include is not None:
        scene_text = scene.read_text().replace(include, f'<include file="{robot_out.name}"/>')
        scene_text = (f"<!-- {header.strip().splitlines()[0].strip()} -->\n" if header else "") + scene_text
        atomic_write(out, lambda f: f.write(scene_text))
        written.insert(0, out)
    return written


def write_calibrated(cal: Calibration, out: str | Path) -> list[Path]:
    """Write the calibrated model (see `write_model`): each fitted value with a comment
    naming the sessions, the date, its 95 % interval and the value it replaces; fixed
    ones stay as the source has them. Returns the paths written."""
    sessions = ", ".join(cal.sessions)
    notes = {n: (f"calibrated: {n} = {_fmt(cal.values[n])} +/- {cal.interval[n]:.2g} {CANDIDATES[n].unit} (95 %), "
                 f"session {sessions}, {cal.date}; was {_fmt(cal.nominal[n])}") for n in cal.free}
    header = (f"  Calibrated by twin calibrate from session {sessions} on {cal.date}: {', '.join(cal.free)} fitted;\n"
              f"  residual {cal.rms_counts_before:.4g} -> {cal.rms_counts_after:.4g} encoder counts RMS. "
              f"Fixed at the source's values: {', '.join(cal.fixed) or 'none'}.")
    return write_model({n: cal.values[n] for n in cal.free}, out, model=cal.model_path, notes=notes, header=header)


def predict_open_loop(model: str | Path, rec: Recording) -> np.ndarray:
    """(n, 2) wheel angles in rad that `model` gives under the recorded voltages, as the
    fit sees them (from rest, the recording's first angles): for drawing the data and a
    fit over each other, before and after."""
    robot = load_robot(model)
    m = robot.model
    n_phys = divides(rec.period_s, float(m.opt.timestep))
    if n_phys is None:
        raise CalibrationError(f"recording '{rec.name}': its tick must be a whole number of the model's steps")
    volts = np.repeat(rec.duty[:-1] * rec.supply_voltage_v, n_phys, axis=0)
    state, _ = mujoco.rollout.rollout(m, mujoco.MjData(m), _initial_state(m, rec), volts)
    rows = np.arange(1, len(rec.time_s)) * n_phys - 1
    q = state[0][rows][:, [1 + robot.left.qpos, 1 + robot.right.qpos]]
    return np.vstack([rec.angles_rad()[:1], q])


# -- recording the twin, and checking a fit closed-loop ------------------------------


def _firmware(robot) -> DsPicFirmware:
    return DsPicFirmware(model_config(model=str(robot.path)))


def record(profile: Callable[[float], tuple[float, float]], duration_s: float, *, model: str | Path = "scene",
           name: str = "twin") -> Recording:
    """Run the twin (Plant and Firmware) under wheel-speed setpoints `profile(t)`, sent at
    the control rate, and record every firmware tick as a HIL session would."""
    robot = load_robot(model)
    fw = _firmware(robot)
    plant = Plant(robot, fw)
    plant.reset(0.0, 0.0, 0.0)
    rate = fw.config.rate_hz
    n_cmd = divides(rate, robot.numerics["control_rate_hz"]) or 1
    n = round(duration_s * rate) + 1
    t = np.arange(n) / rate
    duty, counts, sp = np.zeros((n, 2)), np.zeros((n, 2), dtype=np.int64), np.zeros((n, 2))
    for j in range(n):
        if j % n_cmd == 0:
            fw.command(*profile(float(t[j])), now_s=float(t[j]))
        plant.tick()
        counts[j] = fw.counts
        duty[j] = fw.duty if fw.armed else (0.0, 0.0)
        sp[j] = fw.setpoint_rad_s
    return Recording(name, t, duty, counts, robot.encoder_cpr, fw.config.supply_voltage_v, setpoint_rad_s=sp)


@dataclass(frozen=True)
class Check:
    """A model under a recording's setpoints through the firmware, against the recording.

    angle_rms_counts, angle_max_counts: encoder angle divergence over both wheels;
    speed_rms_rad_s: the firmware's measured wheel speeds against the recording's."""

    session: str
    model_path: Path
    angle_rms_counts: float
    angle_max_counts: float
    speed_rms_rad_s: float
    counts: np.ndarray  # (n, 2) the model's


def closed_loop_check(model: str | Path, rec: Recording) -> Check:
    """Simulate `model` through the firmware under the setpoints `rec` recorded, and compare."""
    if rec.setpoint_rad_s is None:
        raise CalibrationError(f"recording '{rec.name}' carries no setpoints; the closed-loop check needs them")
    robot = load_robot(model)
    fw = _firmware(robot)
    plant = Plant(robot, fw)
    plant.reset(0.0, 0.0, 0.0)
    n = len(rec.time_s)
    counts = np.zeros((n, 2), dtype=np.int64)
    for j in range(n):
        tt = float(rec.time_s[j])
        fw.command(*rec.setpoint_rad_s[j], now_s=tt)
        plant.tick()
        counts[j] = fw.counts
    d = (counts - counts[0]) - (rec.counts - rec.counts[0])
    k = 2.0 * math.pi / rec.encoder_cpr / rec.period_s
    speed = np.diff(counts, axis=0) * k - np.diff(rec.counts, axis=0) * k
    return Check(rec.name, robot.path, float(np.sqrt(np.mean(d.astype(float) ** 2))), float(np.max(np.abs(d))),
                 float(np.sqrt(np.mean(speed ** 2))), counts)
